"""Scene graphs and text: canonical serialisation, parsing and its errors, phi on observations.

Property tests draw arbitrary valid SceneGraphs (`graphs`). phi is checked on hand-made
observations (fast, no MJX) and on real reset observations of every plug and drawer
configuration: those need one MJX reset compile per task (a minute or two on a CPU
each, seconds with a warm compilation cache), shared by a module fixture and marked slow.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vinejax.envs import base, camera, drawer, plug, robot, spatial
from vinejax.scene import graph as G
from vinejax.scene import text as T

CFG = G.GraphConfig()
serialise = jax.jit(T.serialise_node)
canonical = jax.jit(G.canonical)
phi = {task: jax.jit(functools.partial(G.phi, task)) for task in (plug, drawer)}
# the `blocks` ablation: phi with the failure-rule relations on
phi_blocks = {
    task: jax.jit(functools.partial(G.phi, task, cfg=G.GraphConfig(blocks=True)))
    for task in (plug, drawer)
}
geometry = jax.jit(G.object_geometry, static_argnums=0)
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- strategies


def _admissible(classes, held):
    """Every relation a node with these classes (and held object) may hold."""
    out = []
    for pred, (s_kind, o_kind) in G.PREDICATE_ARGS.items():
        p = G.PREDICATES.index(pred)
        if s_kind == "gripper":
            subjects = [G.GRIPPER]
        elif s_kind == "drawer":
            subjects = [c for c in classes if c == G.DRAWER_CLASS]
        else:
            subjects = list(classes)
        for s in subjects:
            if o_kind is None:
                out.append((s, p, G.NONE))
                continue
            objects = [c for c in classes if c != s]
            if o_kind == "socket":
                objects = [c for c in objects if c in G.SOCKET_CLASSES]
            if pred == "holding":
                objects = [c for c in objects if c == held]
            out += [(s, p, o) for o in objects]
    return out


@st.composite
def graphs(draw, cfg=CFG):
    """Valid SceneGraphs in arbitrary slot order, with junk in the invalid slots."""
    n = draw(st.integers(0, cfg.max_objects))
    classes = draw(
        st.lists(st.integers(0, len(G.CLASSES) - 1), min_size=n, max_size=n, unique=True)
    )
    ints = lambda hi: st.integers(0, hi - 1)
    junk = lambda hi, k: draw(st.lists(ints(hi), min_size=k, max_size=k))
    pad = cfg.max_objects - n
    obj_class = classes + junk(len(G.CLASSES), pad)
    colour = junk(len(G.COLOURS), cfg.max_objects)
    size = junk(len(G.SIZES), cfg.max_objects)
    box = []
    for _ in range(cfg.max_objects):
        x = sorted(junk(cfg.bins, 2))
        y = sorted(junk(cfg.bins, 2))
        box.append([x[0], y[0], x[1], y[1]])
    graspable = [c for c in classes if c in G.GRASPABLE]
    held = draw(st.sampled_from([G.NONE] + graspable))
    triples = _admissible(classes, held)
    rels = (
        draw(st.lists(st.sampled_from(triples), unique=True, max_size=cfg.max_relations))
        if triples
        else []
    )
    holding = (G.GRIPPER, G.PREDICATES.index("holding"), held)
    if held != G.NONE and holding not in rels:  # as phi: a held object says so
        rels = [holding] + rels[: cfg.max_relations - 1]
    r_pad = cfg.max_relations - len(rels)
    rel = np.array(
        rels + list(zip(junk(G.GRIPPER, r_pad), junk(len(G.PREDICATES), r_pad), junk(3, r_pad))),
        np.int32,
    ).reshape(cfg.max_relations, 3)
    return G.SceneGraph(
        obj_class=jnp.array(obj_class, jnp.int32),
        obj_colour=jnp.array(colour, jnp.int32),
        obj_size=jnp.array(size, jnp.int32),
        obj_box=jnp.array(box, jnp.int32),
        obj_valid=jnp.arange(cfg.max_objects) < n,
        gripper_xy=jnp.array(junk(cfg.bins, 2), jnp.int32),
        gripper_open=jnp.asarray(held == G.NONE and draw(st.booleans())),  # held: closed
        held=jnp.asarray(held, jnp.int32),
        rel_subject=jnp.asarray(rel[:, 0]),
        rel_predicate=jnp.asarray(rel[:, 1]),
        rel_object=jnp.asarray(rel[:, 2]),
        rel_valid=jnp.arange(cfg.max_relations) < len(rels),
    )


def _permute(graph, obj_perm, rel_perm):
    g = graph
    return G.SceneGraph(
        obj_class=g.obj_class[obj_perm],
        obj_colour=g.obj_colour[obj_perm],
        obj_size=g.obj_size[obj_perm],
        obj_box=g.obj_box[obj_perm],
        obj_valid=g.obj_valid[obj_perm],
        gripper_xy=g.gripper_xy,
        gripper_open=g.gripper_open,
        held=g.held,
        rel_subject=g.rel_subject[rel_perm],
        rel_predicate=g.rel_predicate[rel_perm],
        rel_object=g.rel_object[rel_perm],
        rel_valid=g.rel_valid[rel_perm],
    )


# ----------------------------------------------------------------------------- vocabulary


def test_token_ids_are_positions_in_the_pinned_word_list():
    assert T.WORDS[0] == "<pad>" and T.PAD == 0
    assert len(set(T.WORDS)) == T.VOCAB_SIZE == 93
    assert all(T.ID[w] == i for i, w in enumerate(T.WORDS))
    for w in G.CLASSES + G.COLOURS + G.SIZES + G.PREDICATES + base.VERBS + ("socket_2", "table"):
        assert w in T.ID
    # changing any token id must be a deliberate edit of this digest
    assert (
        T.vocabulary_digest() == "9d018dc44f01bc300dd88bbb3e1d0953b39541ae19bde79f91ba58e07709e0d0"
    )


def test_words_round_trip_and_unknown_words_are_named():
    tokens = T.from_words("<node> gripper x3 y4 open held none <sep> </node>")
    assert T.to_words(tokens) == "<node> gripper x3 y4 open held none <sep> </node>"
    assert T.to_words(np.concatenate([tokens, np.zeros(3, np.int32)])).endswith("</node>")
    with pytest.raises(ValueError, match=r"unknown word 'grip' at position 1"):
        T.from_words("<node> grip x3")
    with pytest.raises(ValueError, match=r"unknown token id 93 at position 2"):
        T.to_words(np.array([5, 1, 93]))


def test_every_task_colour_gets_the_word_a_person_would_use():
    expected = {
        plug.COLOURS["small"]: "white",
        plug.COLOURS["round"]: "blue",
        plug.COLOURS["rectangular"]: "black",
        plug.COLOURS["strip"]: "white",
        plug.COLOURS["strip_unseen"]: "red",
        drawer.COLOURS["spam"]: "blue",
        drawer.COLOURS["salmon"]: "pink",
        drawer.COLOURS["box"]: "yellow",
        drawer.COLOURS["can"]: "grey",
        drawer.COLOURS["mug"]: "white",
        drawer.COLOURS["bowl"]: "brown",
        drawer.COLOURS["box_red"]: "red",
        drawer.COLOURS["can_green"]: "green",
        drawer.COLOURS["drawer"]: "brown",
    }
    palette = np.array([rgb for _, rgb in G.PALETTE])
    for rgb, word in expected.items():
        assert G.COLOURS[np.argmin(((palette - rgb) ** 2).sum(1))] == word, (rgb, word)


# ----------------------------------------------------------------------------- nodes


@SETTINGS
@given(graphs())
def test_parse_inverts_serialise_for_any_valid_graph(graph):
    g = canonical(graph)
    tokens = serialise(graph)
    assert tokens.shape == (T.NODE_LEN,)
    assert G.equal(T.parse_node(tokens), g)
    assert G.equal(canonical(g), g)  # canonical is idempotent


@SETTINGS
@given(graphs(), graphs())
def test_equal_graphs_give_equal_tokens_and_different_graphs_different_tokens(a, b):
    same = G.equal(canonical(a), canonical(b))
    assert np.array_equal(serialise(a), serialise(b)) == same
    assert np.array_equal(serialise(a), serialise(canonical(a)))


@SETTINGS
@given(graphs(), st.randoms(use_true_random=False))
def test_permuting_object_and_relation_slots_keeps_the_tokens(graph, rnd):
    obj_perm = np.array(rnd.sample(range(CFG.max_objects), CFG.max_objects))
    rel_perm = np.array(rnd.sample(range(CFG.max_relations), CFG.max_relations))
    shuffled = _permute(graph, obj_perm, rel_perm)
    assert np.array_equal(serialise(shuffled), serialise(graph))


@settings(max_examples=10, deadline=None)
@given(st.lists(graphs(), min_size=4, max_size=4))
def test_serialise_node_vmaps_over_a_batch(gs):
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *gs)
    tokens = jax.jit(jax.vmap(T.serialise_node))(batch)
    for g, row in zip(gs, tokens):
        assert np.array_equal(row, serialise(g))


def test_node_and_edge_lengths_follow_the_config():
    assert T.NODE_LEN == 7 + 7 * 7 + 1 + 3 * 16 + 1 == 106
    small = G.GraphConfig(max_objects=3, max_relations=4)
    tokens = serialise(G.empty(small))
    assert tokens.shape == (T.node_len(small),) == (7 + 21 + 1 + 12 + 1,)
    assert T.to_words(tokens) == ("<node> gripper x0 y0 closed held none <sep> </node>")


# A valid node (objects in canonical order) that the malformed cases below edit.
NODE = (
    "<node> gripper x8 y3 closed held small "
    "small white little x6 y6 x7 y7 rectangular black medium x4 y6 x5 y7 "
    "strip white large x8 y7 x10 y9 socket_0 white little x8 y8 x8 y8 "
    "socket_1 white little x9 y8 x9 y8 <sep> "
    "rectangular inside_socket socket_0 rectangular blocks socket_1 strip on_table "
    "gripper holding small </node>"
)


def _edit(text, old, new, count=1):
    assert old in text
    return text.replace(old, new, count)


def test_the_reference_node_parses():
    g = T.parse_node(T.from_words(NODE))
    assert int(g.held) == G.CLASSES.index("small")
    assert T.to_words(serialise(g)) == NODE


MALFORMED_NODES = [
    # (edited text, bad word, its position, what the message says)
    (_edit(NODE, "<node>", "<edge>"), "<edge>", 0, "expected '<node>'"),
    (_edit(NODE, " </node>", ""), "<end>", 54, "missing </node>"),
    (_edit(NODE, " </node>", " <pad> </node>"), "<pad>", 54, "missing </node>"),
    (_edit(NODE, "strip on_table", "strip on_table table"), "table", 51, "relation subject"),
    (_edit(NODE, "small </node>", "small strip left_of </node>"), "</node>", 56, "takes an obj"),
    (_edit(NODE, "strip on_table", "bowl on_table"), "bowl", 49, "not in the node"),
    (_edit(NODE, "strip on_table", "small left_of round"), "round", 51, "not in the node"),
    (_edit(NODE, "strip on_table", "small left_of small"), "small", 51, "on itself"),
    (_edit(NODE, "strip on_table", "gripper on_table"), "gripper", 49, "does not take"),
    (_edit(NODE, "strip on_table", "strip holding small"), "strip", 49, "subject of holding"),
    (_edit(NODE, "blocks socket_1", "inside_socket strip"), "strip", 48, "takes a socket"),
    (_edit(NODE, "strip on_table", "small drawer_open"), "small", 49, "state of the drawer"),
    (_edit(NODE, "holding small", "holding rectangular"), "rectangular", 53, "disagrees"),
    (_edit(NODE, "strip on_table", "small strip"), "strip", 50, "expected a predicate"),
    (_edit(NODE, "strip on_table", "strip on_table strip on_table"), "strip", 51, "repeated"),
    (_edit(NODE, "held small", "held round"), "round", 6, "not in the node"),
    (_edit(NODE, "held small", "held strip"), "strip", 6, "not graspable"),
    (_edit(NODE, "closed held", "open held"), "small", 6, "held with the gripper open"),
    (_edit(NODE, " gripper holding small", ""), "</node>", 51, "without its relation"),
    (_edit(NODE, "x6 y6 x7 y7", "x6 y6 x5 y7"), "x5", 12, "lo > hi"),
    (_edit(NODE, "x6 y6 x7 y7", "x6 y6 x7 y5"), "y5", 13, "lo > hi"),
    (_edit(NODE, "x6 y6 x7 y7", "y6 x6 x7 y7"), "y6", 10, "an x bin"),
    (_edit(NODE, "small white little", "small little white"), "little", 8, "a colour word"),
    (_edit(NODE, "strip white large", "small white large"), "small", 21, "repeated object"),
    (_edit(NODE, " <sep>", ""), "rectangular", 42, "'<sep>'"),
    (_edit(NODE, "held small", "small"), "small", 5, "expected 'held'"),
    (NODE + " strip", "strip", 55, "after </node>"),
]


@pytest.mark.parametrize("text,word,pos,why", MALFORMED_NODES)
def test_malformed_node_raises_naming_the_token_and_position(text, word, pos, why):
    with pytest.raises(ValueError) as err:
        T.parse_node(T.from_words(text))
    msg = str(err.value)
    assert f"{word!r} at position {pos}" in msg, msg
    assert why in msg, msg


def test_node_parse_checks_sizes_and_bins_against_the_config():
    tokens = T.from_words(NODE)
    with pytest.raises(ValueError, match=r"'x10' at position 26 \(out of range for 10 bins\)"):
        T.parse_node(tokens, G.GraphConfig(bins=10))
    with pytest.raises(ValueError, match=r"'socket_1' at position 35.*max_objects=4"):
        T.parse_node(tokens, G.GraphConfig(max_objects=4))
    with pytest.raises(ValueError, match=r"'gripper' at position 51.*max_relations=3"):
        T.parse_node(tokens, G.GraphConfig(max_relations=3))
    with pytest.raises(ValueError, match=r"unknown token id -1 at position 3"):
        T.parse_node(np.concatenate([tokens[:3], [-1], tokens[4:]]))


def test_graph_config_rejects_bad_values():
    with pytest.raises(ValueError, match=r"GraphConfig.bins=17"):
        G.GraphConfig(bins=17)
    with pytest.raises(ValueError, match=r"GraphConfig.max_objects=0"):
        G.GraphConfig(max_objects=0)
    with pytest.raises(ValueError, match=r"NoiseConfig.drop_relation_prob=1.5"):
        G.NoiseConfig(drop_relation_prob=1.5)


# ----------------------------------------------------------------------------- edges


def _node(class_names, cfg=CFG):
    """A canonical node holding these objects (boxes and attributes irrelevant to edges)."""
    g = G.empty(cfg)
    n = len(class_names)
    cls = (
        jnp.zeros(cfg.max_objects, jnp.int32)
        .at[:n]
        .set(jnp.array([G.CLASSES.index(c) for c in class_names], jnp.int32))
    )
    return canonical(G.replace(g, obj_class=cls, obj_valid=jnp.arange(cfg.max_objects) < n))


PLUG_NODE = _node(plug.CHARGERS + ("strip",) + G.SOCKETS)
V = {v: i for i, v in enumerate(base.VERBS)}


def _edge_cases():
    """(task, node, edge, words) for every verb, object and target of both tasks."""
    cases = []
    for obj, name in enumerate(plug.CHARGERS):
        cases.append((plug, PLUG_NODE, (V["grasp"], obj, 0), f"grasp {name}"))
        for k in range(plug.MAX_SOCKETS):
            cases.append((plug, PLUG_NODE, (V["insert"], obj, k), f"insert {name} socket_{k}"))
    cases.append((plug, PLUG_NODE, (T.DONE, 0, 0), "<done>"))
    for target in drawer.TARGETS:
        for distractor in drawer.DISTRACTORS:
            node = _node((target, distractor, "drawer"))
            for obj, name in enumerate((target, distractor)):
                cases += [
                    (drawer, node, (V["pick"], obj, 0), f"pick {name}"),
                    (drawer, node, (V["place"], obj, 0), f"place {name} table"),
                    (drawer, node, (V["push"], obj, 0), f"push {name}"),
                    (drawer, node, (V["put"], obj, 0), f"put {name} drawer centre"),
                    (drawer, node, (V["put"], obj, 1), f"put {name} drawer beside"),
                ]
            cases.append((drawer, node, (V["close"], 2, 0), "close drawer"))
            cases.append((drawer, node, (T.DONE, 0, 0), "<done>"))
    return cases


def test_every_edge_round_trips_through_its_words():
    cases = _edge_cases()
    assert len(cases) == 13 + 8 * 12
    jitted = {
        task.NAME: jax.jit(functools.partial(T.serialise_edge, task=task))
        for task in (plug, drawer)
    }
    for task, node, edge, words in cases:
        tokens = T.serialise_edge(np.array(edge), task, node)
        assert tokens.shape == (T.EDGE_LEN,)
        assert T.to_words(tokens) == f"<edge> {words} </edge>", (edge, words)
        assert np.array_equal(jitted[task.NAME](jnp.array(edge), node=node), tokens)
        assert tuple(T.parse_edge(tokens, task, node)) == edge, words


def test_operator_plans_render_as_edges():

    plan, n = plug.plan(("small", "round", "rectangular"))
    words = [T.to_words(T.serialise_edge(e, plug, PLUG_NODE)) for e in np.asarray(plan)[:n]]
    assert words[:2] == ["<edge> grasp small </edge>", "<edge> insert small socket_0 </edge>"]
    assert words[-1] == "<edge> insert rectangular socket_2 </edge>"
    plan, n = drawer.plan("leave")
    node = _node(("salmon", "can", "drawer"))
    words = [T.to_words(T.serialise_edge(e, drawer, node)) for e in np.asarray(plan)[:n]]
    assert words == [
        "<edge> pick salmon </edge>",
        "<edge> put salmon drawer beside </edge>",
        "<edge> close drawer </edge>",
    ]


TWO_SOCKET_NODE = _node(("small", "rectangular", "strip", "socket_0", "socket_1"))
SPAM_BOX = _node(("spam", "box", "drawer"))


@pytest.mark.parametrize(
    "task,node,edge,match",
    [
        (plug, PLUG_NODE, (V["push"], 0, 0), r"verb 4 .* not a plug verb \(grasp, insert\)"),
        (plug, PLUG_NODE, (V["grasp"], 3, 0), r"object 3 of edge .*grasp takes 0 \(small\)"),
        (plug, TWO_SOCKET_NODE, (V["grasp"], 1, 0), r"object 1 \(round\) .* not in the node"),
        (plug, TWO_SOCKET_NODE, (V["insert"], 0, 2), r"socket 2 of edge .* not in the node"),
        (plug, PLUG_NODE, (V["insert"], 0, 3), r"target 3 of edge .*insert takes \[0, 1, 2\]"),
        (drawer, SPAM_BOX, (V["close"], 1, 0), r"object 1 of edge .*close takes 2 \(drawer\)"),
        (drawer, SPAM_BOX, (V["put"], 0, 2), r"target 2 of edge .*put takes \[0, 1\]"),
        (drawer, SPAM_BOX, (V["grasp"], 0, 0), r"verb 0 .* not a drawer verb"),
    ],
)
def test_serialising_a_bad_edge_names_the_bad_value(task, node, edge, match):
    with pytest.raises(ValueError, match=match):
        T.serialise_edge(np.array(edge), task, node)


@pytest.mark.parametrize(
    "task,node,text,word,pos,why",
    [
        (plug, PLUG_NODE, "<edge> push small </edge>", "push", 1, "a plug verb"),
        (plug, TWO_SOCKET_NODE, "<edge> grasp round </edge>", "round", 2, "not in the node"),
        (plug, PLUG_NODE, "<edge> grasp strip </edge>", "strip", 2, "grasp cannot take it"),
        (plug, PLUG_NODE, "<edge> grasp table </edge>", "table", 2, "an object of the node"),
        (plug, TWO_SOCKET_NODE, "<edge> insert small socket_2 </edge>", "socket_2", 3, "not in"),
        (plug, PLUG_NODE, "<edge> insert small </edge>", "</edge>", 3, "a socket"),
        (plug, PLUG_NODE, "<edge> grasp small socket_0 </edge>", "socket_0", 3, "missing </edge>"),
        (plug, PLUG_NODE, "<edge> grasp small", "<end>", 3, "missing </edge>"),
        (plug, PLUG_NODE, "<edge> <done> small </edge>", "small", 2, "missing </edge>"),
        (plug, PLUG_NODE, "<node> grasp small </edge>", "<node>", 0, "'<edge>'"),
        (drawer, SPAM_BOX, "<edge> pick can </edge>", "can", 2, "not in the node"),
        (drawer, SPAM_BOX, "<edge> close spam </edge>", "spam", 2, "close cannot take it"),
        (drawer, SPAM_BOX, "<edge> place box drawer </edge>", "drawer", 3, "'table'"),
        (drawer, SPAM_BOX, "<edge> put spam table </edge>", "table", 3, "'drawer'"),
        (drawer, SPAM_BOX, "<edge> put spam drawer </edge>", "</edge>", 4, "'centre' or"),
        (drawer, SPAM_BOX, "<edge> close drawer </edge> box", "box", 4, "after </edge>"),
    ],
)
def test_malformed_edge_raises_naming_the_token_and_position(task, node, text, word, pos, why):
    with pytest.raises(ValueError) as err:
        T.parse_edge(T.from_words(text), task, node)
    msg = str(err.value)
    assert f"{word!r} at position {pos}" in msg, msg
    assert why in msg, msg


# ----------------------------------------------------------------------------- instructions


def test_every_configuration_has_an_instruction_that_parses_back():
    for task in (plug, drawer):
        table = T.instructions(task)
        assert table.shape == (len(task.CONFIG_NAMES), T.INSTR_LEN)
        for i, c in enumerate(task.config_table()):
            assert np.array_equal(T.instruction(task, c.name), table[i])
            got = T.parse_instruction(table[i], task)
            want = (
                tuple(n for n in plug.CHARGERS if n in c.instructed)
                if task is plug
                else (c.target,)
            )
            assert got == T.Instruction(task.NAME, want)
    assert (
        T.to_words(T.instruction(plug, "seen/A/2s")) == "<instr> insert small rectangular </instr>"
    )
    assert (
        T.to_words(T.instruction(drawer, "seen/B/can/salmon"))
        == "<instr> put salmon drawer close drawer </instr>"
    )


@pytest.mark.parametrize(
    "task,text,word,pos,why",
    [
        (plug, "<instr> insert round small </instr>", "small", 3, "out of order"),
        (plug, "<instr> insert small small </instr>", "small", 3, "out of order"),
        (plug, "<instr> insert </instr>", "</instr>", 2, "a charger"),
        (plug, "<instr> insert strip </instr>", "strip", 2, "a charger"),
        (plug, "<instr> put spam drawer close drawer </instr>", "put", 1, "'insert'"),
        (drawer, "<instr> put box drawer close drawer </instr>", "box", 2, "a target"),
        (drawer, "<instr> put spam drawer close </instr>", "</instr>", 5, "'drawer'"),
        (drawer, "<instr> put spam drawer close drawer", "<end>", 6, "missing </instr>"),
    ],
)
def test_malformed_instruction_raises_naming_the_token_and_position(task, text, word, pos, why):
    with pytest.raises(ValueError) as err:
        T.parse_instruction(T.from_words(text), task)
    msg = str(err.value)
    assert f"{word!r} at position {pos}" in msg, msg
    assert why in msg, msg


def test_instruction_names_unknown_configurations_and_tasks():
    with pytest.raises(ValueError, match=r"unknown plug configuration 'seen/D/3s'"):
        T.instruction(plug, "seen/D/3s")
    with pytest.raises(ValueError, match=r"drawer configuration id 16 out of range 0..15"):
        T.instruction(drawer, 16)
    with pytest.raises(ValueError, match=r"unknown task 'kitchen'; known: plug, drawer"):
        T.instruction("kitchen", 0)


# ----------------------------------------------------------------------------- noise


NOISY = G.GraphConfig(
    noise=G.NoiseConfig(box_jitter_prob=0.3, box_jitter_bins=2, drop_relation_prob=0.2)
)


perturb_noisy = jax.jit(functools.partial(G.perturb, cfg=NOISY))


@settings(max_examples=40, deadline=None)
@given(graphs(), st.integers(0, 2**31 - 1))
def test_perturb_keeps_any_graph_valid_and_only_jitters_and_drops(graph, seed):
    g = canonical(graph)
    n = perturb_noisy(jax.random.key(seed), g)
    assert G.equal(T.parse_node(serialise(n), NOISY), n)  # still a valid, canonical graph
    assert np.array_equal(n.obj_class, g.obj_class) and np.array_equal(n.obj_valid, g.obj_valid)
    d = np.abs(np.asarray(n.obj_box) - np.asarray(g.obj_box))
    assert d.max(initial=0) <= 2  # re-sorting the two ends never moves one further
    before = {tuple(r) for r, v in zip(_triples(g), np.asarray(g.rel_valid)) if v}
    after = {tuple(r) for r, v in zip(_triples(n), np.asarray(n.rel_valid)) if v}
    assert after <= before


HOLDING = G.PREDICATES.index("holding")


def test_perturb_jitters_and_drops_at_the_configured_rates():
    g = T.parse_node(T.from_words(NODE))
    valid = np.asarray(g.obj_valid)
    wide = np.where(valid[:, None], [3, 3, 12, 12], 0)  # no clipping, no re-sorting
    g = G.replace(g, obj_box=jnp.asarray(wide, jnp.int32))
    keys = jax.random.split(jax.random.key(2), 4000)
    noisy = jax.jit(jax.vmap(functools.partial(G.perturb, cfg=NOISY), in_axes=(0, None)))(keys, g)
    delta = (np.asarray(noisy.obj_box) - wide)[:, valid]  # [4000, 5, 4]
    assert abs(np.mean(delta != 0) - 0.3) < 0.01
    assert set(np.unique(delta)) == {-2, -1, 0, 1, 2}
    assert abs(np.mean(delta > 0) - np.mean(delta < 0)) < 0.01
    holding = lambda x: np.asarray(x.rel_valid) & (np.asarray(x.rel_predicate) == HOLDING)
    assert holding(g).sum() == 1 and holding(noisy).sum(1).min() == 1  # never dropped
    droppable = int(np.sum(g.rel_valid)) - 1
    kept = np.asarray(noisy.rel_valid).sum(1) - 1
    assert abs(1 - kept.mean() / droppable - 0.2) < 0.015
    assert G.equal(perturb_noisy(keys[7], g), jax.tree.map(lambda a: a[7], noisy))


@settings(max_examples=10, deadline=None)
@given(graphs())
def test_perturb_without_noise_is_the_identity(g):
    cfg = G.GraphConfig(noise=G.NoiseConfig(box_jitter_prob=0.0, drop_relation_prob=0.0))
    g = canonical(g)
    assert G.equal(G.perturb(jax.random.key(0), g, cfg), g)


def _triples(g):
    return np.stack([g.rel_subject, g.rel_predicate, g.rel_object], 1)


# ----------------------------------------------------------------------------- phi: hand-made


def _pack_plug(pos, yaw, fingers, arm_q=robot.HOME_Q, present=(1, 1, 1, 1), n_sockets=3):
    """A plug observation (the layout of plug.observe) from poses; chargers upright."""
    size = np.array([plug.SMALL_BODY[0], (0.015, 0.015, 0.016), plug.RECT_BODY[0], plug.STRIP_HALF])
    colour = np.array([plug.COLOURS[n] for n in plug.OBJECTS])
    quat = np.asarray(spatial.yaw_quat(jnp.asarray(yaw, jnp.float32)))
    per = np.concatenate(
        [np.asarray(pos), quat, size, colour, np.eye(4), np.asarray(present)[:, None]], 1
    )
    proprio = np.concatenate([arm_q, np.zeros(6), fingers])
    return jnp.asarray(np.concatenate([proprio, per.ravel(), [n_sockets]]), jnp.float32)


STRIP = (0.42, 0.10, 0.3)  # x, y, yaw


def _seated(socket, charger_yaw_offset=0.0):
    """World origin (plug bottom) and yaw of a charger seated in `socket` of STRIP."""
    x, y, yaw = STRIP
    local = np.array([0.0, float(plug.socket_y()[socket]), plug.POCKET_FLOOR])
    world = np.array([x, y, 0.0]) + np.asarray(spatial.yaw_matrix(jnp.float32(yaw))) @ local
    return world, yaw + charger_yaw_offset


def _on_table(i, x, y):
    return np.array([x, y, -plug.SUNK[i] + 0.0005])


TOOL = np.asarray(robot.forward_kinematics(jnp.array(robot.HOME_Q))[0])


def _relations(g):
    words = lambda r: G.REFERENTS[r] if r >= 0 else None
    return {
        (words(s), G.PREDICATES[p], words(o))
        for s, p, o, v in zip(g.rel_subject, g.rel_predicate, g.rel_object, g.rel_valid)
        if v
    }


def _plug_scene(rect_socket, small="held", n_sockets=3, rect_yaw_offset=0.0):
    rect_pos, rect_yaw = _seated(rect_socket, rect_yaw_offset)
    if small == "held":  # body centre at the tool point, pads squeezing its 28 mm width
        small_pos = TOOL - np.array([0.0, 0.0, plug.SUNK[0] + plug.SMALL_BODY[0][2]])
        small_yaw, fingers = 0.0, (0.014, 0.014)
    else:
        small_pos, small_yaw = _seated(small)
        fingers = (robot.FINGER_TRAVEL,) * 2
    pos = [small_pos, _on_table(1, 0.40, -0.16), rect_pos, (STRIP[0], STRIP[1], 0.0)]
    yaw = [small_yaw, 0.1, rect_yaw, STRIP[2]]
    return _pack_plug(pos, yaw, fingers, n_sockets=n_sockets)


def test_phi_sees_a_seated_rectangular_charger_block_its_free_neighbour_and_a_held_charger():
    g = phi_blocks[plug](_plug_scene(rect_socket=0))
    rel = _relations(g)
    assert ("rectangular", "inside_socket", "socket_0") in rel
    assert ("rectangular", "blocks", "socket_1") in rel
    assert ("gripper", "holding", "small") in rel
    assert ("round", "on_table", None) in rel and ("strip", "on_table", None) in rel
    assert not any(r[0] == "small" and r[1] == "on_table" for r in rel)
    assert not any(r[1] == "blocks" and r[2] in ("socket_0", "socket_2") for r in rel)
    assert G.CLASSES[int(g.held)] == "small" and not bool(g.gripper_open)
    assert G.equal(T.parse_node(serialise(g)), g)


def test_a_seated_rectangular_charger_in_the_middle_blocks_both_neighbours_of_a_3_socket_strip():
    blocked = lambda g: {r[2] for r in _relations(g) if r[1] == "blocks"}
    assert blocked(phi_blocks[plug](_plug_scene(rect_socket=1))) == {"socket_0", "socket_2"}
    # socket 2 is capped on a 2-socket strip: not in the node, so not blocked
    g2 = phi_blocks[plug](_plug_scene(rect_socket=1, n_sockets=2))
    assert blocked(g2) == {"socket_0"}
    assert G.SOCKETS[2] not in [G.CLASSES[c] for c, v in zip(g2.obj_class, g2.obj_valid) if v]


def test_an_occupied_neighbour_is_not_blocked_and_an_unkeyed_plug_is_not_seated():
    g = phi_blocks[plug](_plug_scene(rect_socket=0, small=1))
    rel = _relations(g)
    assert {
        ("rectangular", "inside_socket", "socket_0"),
        ("small", "inside_socket", "socket_1"),
    } <= rel
    assert not any(r[1] == "blocks" for r in rel)
    assert int(g.held) == G.NONE and bool(g.gripper_open)
    # the rectangular plug is keyed: turned 90 degrees it is not in the socket
    turned = _relations(phi_blocks[plug](_plug_scene(rect_socket=0, rect_yaw_offset=math.pi / 2)))
    assert not any(r[0] == "rectangular" for r in turned if r[1] in ("inside_socket", "blocks"))


def test_absent_chargers_are_not_in_the_node_and_phi_rejects_a_foreign_observation():
    pos = [_on_table(0, 0.3, -0.1), plug.PARK[1] + (0.0,), _on_table(2, 0.3, -0.2), (0.4, 0.1, 0)]
    obs = _pack_plug(pos, [0, 0, 0, 0], (0.036, 0.036), present=(1, 0, 1, 1), n_sockets=2)
    g = phi[plug](obs)
    names = [G.CLASSES[c] for c, v in zip(g.obj_class, g.obj_valid) if v]
    assert names == ["small", "rectangular", "strip", "socket_0", "socket_1"]
    with pytest.raises(ValueError, match=r"observation of size .* for task 'drawer'"):
        G.phi(drawer, obs)
    with pytest.raises(ValueError, match=r"unknown task 'kitchen'"):
        G.phi("kitchen", obs)
    with pytest.raises(ValueError, match=r"7 objects; GraphConfig.max_objects=5"):
        G.phi(plug, obs, G.GraphConfig(max_objects=5))


def _pack_drawer(target_pos, distractor_local, opening, fingers=(0.036, 0.036), kinds=(0, 0)):
    """A drawer observation (layout of drawer.observe): spam or salmon, a distractor lying in
    the tray at tray-frame (x, y), the tray `opening` out."""
    tilt = math.radians(drawer.TILT_DEG)
    tray_o = np.array([drawer.CABINET_X - opening, drawer.CABINET_Y, drawer.DRAWER_Z])
    tray_r = np.array(
        [[math.cos(tilt), 0, -math.sin(tilt)], [0, 1, 0], [math.sin(tilt), 0, math.cos(tilt)]]
    )
    tray_q = np.array([math.cos(-tilt / 2), 0.0, math.sin(-tilt / 2), 0.0])
    d_pos = tray_o + tray_r @ np.array([distractor_local[0], distractor_local[1], drawer.FLOOR])
    half_t = [drawer.SPAM[1], (0.027, 0.027, 0.028)][kinds[0]]
    half_d = [drawer.BOX[1], (0.022, 0.060, 0.022)][kinds[1]]
    half = np.array([half_t, half_d, (drawer.TRAY_DEPTH / 2, drawer.TRAY_HALF_WIDTH, 0.0275)])
    names = (drawer.TARGETS[kinds[0]], drawer.DISTRACTORS[kinds[1]], "drawer")
    colour = np.array([drawer.COLOURS[n] for n in names])
    onehot = np.eye(len(drawer.CLASSES))[[drawer.CLASSES.index(n) for n in names]]
    quat = np.array([[1.0, 0, 0, 0], tray_q, tray_q])
    pos = np.array([target_pos, d_pos, tray_o])
    per = np.concatenate([pos, quat, half, colour, onehot], 1)
    proprio = np.concatenate([robot.HOME_Q, np.zeros(6), fingers])
    return jnp.asarray(np.concatenate([proprio, per.ravel(), [opening]]), jnp.float32)


def test_a_distractor_in_the_exposed_tray_blocks_the_drawer_until_pushed_under_the_cabinet():
    at_front = _relations(phi_blocks[drawer](_pack_drawer((0.3, -0.2, 0.0), (0.066, 0.0), 0.11)))
    assert {
        ("spam", "on_table", None),
        ("box", "in_drawer", None),
        ("box", "blocks", "drawer"),
        ("drawer", "drawer_open", None),
    } <= at_front
    pushed = _relations(phi_blocks[drawer](_pack_drawer((0.3, -0.2, 0.0), (0.17, 0.0), 0.11)))
    assert ("box", "in_drawer", None) in pushed and ("box", "blocks", "drawer") not in pushed


def test_phi_sees_a_closed_drawer_and_a_held_target():
    centre_to_bottom = np.array([0.0, 0.0, 0.028])  # salmon: grasped at its centre
    obs = _pack_drawer(TOOL - centre_to_bottom, (0.20, 0.0), 0.0, (0.027, 0.027), kinds=(1, 1))
    g = phi[drawer](obs)
    rel = _relations(g)
    assert ("drawer", "drawer_closed", None) in rel and ("drawer", "drawer_open", None) not in rel
    assert ("gripper", "holding", "salmon") in rel and ("can", "in_drawer", None) in rel
    assert not any(r[1] == "blocks" for r in rel)  # nothing is exposed in a closed drawer
    assert G.CLASSES[int(g.held)] == "salmon"
    # open fingers hold nothing, wherever the object is
    g_open = phi[drawer](obs.at[12:14].set(robot.FINGER_TRAVEL))
    assert int(g_open.held) == G.NONE and bool(g_open.gripper_open)


# ----------------------------------------------------------------------------- phi: real resets


def _reset_obs(task):
    params = task.make_params(engine="c", threads=1)
    ids = base.config_ids(params, task.CONFIG_NAMES)
    keys = jax.random.split(jax.random.key(0), len(task.CONFIG_NAMES))
    states = jax.jit(jax.vmap(task.reset, in_axes=(None, 0, 0)))(params, keys, ids)
    return states


@pytest.fixture(scope="module")
def resets():
    """Reset states of every configuration of both tasks (C engine: no MJX compile)."""
    return {task.NAME: _reset_obs(task) for task in (plug, drawer)}


def _nodes(task, states, cfg=G.GraphConfig()):
    graphs_ = jax.jit(jax.vmap(functools.partial(G.phi, task, cfg=cfg)))(states.obs)
    return [jax.tree.map(lambda a, i=i: a[i], graphs_) for i in range(len(task.CONFIG_NAMES))]


def _names(g):
    return [G.CLASSES[c] for c, v in zip(g.obj_class, g.obj_valid) if v]


def _boxes_in_image(task, obs):
    cam = camera.default_camera()
    geo = geometry(task, obs)
    uv, depth = camera.project(cam, camera.box_corners(geo["centre"], geo["rot"], geo["half"]))
    uv, valid = np.asarray(uv), np.asarray(geo["valid"])
    assert np.all(np.asarray(depth)[valid] > 0)
    assert np.all((uv[valid] >= 0) & (uv[valid] <= [cam.width, cam.height]))


@pytest.mark.slow
def test_phi_of_every_plug_reset_round_trips_and_says_what_the_scene_is(resets):
    states = resets[plug.NAME]
    configs = plug.config_table()
    nodes = _nodes(plug, states)
    assert G.equal(phi[plug](states.obs[0]), nodes[0])  # vmap agrees with one example
    first = jax.tree.map(lambda a: a[0], states)
    assert G.equal(jax.jit(functools.partial(G.phi_state, plug))(first), nodes[0])
    for c, obs, g in zip(configs, states.obs, nodes):
        assert G.equal(T.parse_node(serialise(g)), g), c.name
        chargers = [n for n in plug.CHARGERS if n in c.instructed]
        sockets = list(G.SOCKETS[: c.n_sockets])
        assert _names(g) == chargers + ["strip"] + sockets, c.name
        assert int(g.held) == G.NONE and bool(g.gripper_open)
        rel = _relations(g)
        supported = {r[0] for r in rel if r[1] == "on_table"}
        assert supported == set(chargers) | {"strip"}, c.name
        assert not any(r[1] in ("inside_socket", "blocks", "holding") for r in rel)
        _boxes_in_image(plug, obs)
        box = np.asarray(g.obj_box)[np.asarray(g.obj_valid)]
        assert np.all(box[:, :2] <= box[:, 2:]) and box.max() < CFG.bins
    colours = {c.name: G.COLOURS[int(g.obj_colour[3])] for c, g in zip(configs, nodes)}
    assert colours["unseen/strip_colour"] == "red" and colours["seen/A/3s"] == "white"
    sizes = {c.name: G.SIZES[int(g.obj_size[0])] for c, g in zip(configs, nodes)}
    assert sizes["unseen/charger_shape"] == "medium" and sizes["seen/B/3s"] == "little"


@pytest.mark.slow
def test_phi_of_every_drawer_reset_round_trips_and_says_what_the_scene_is(resets):
    states = resets[drawer.NAME]
    configs = drawer.config_table()
    for c, obs, g, in_drawer in zip(
        configs,
        states.obs,
        _nodes(drawer, states, G.GraphConfig(blocks=True)),
        np.asarray(states.info["in_drawer"]),
    ):
        assert G.equal(T.parse_node(serialise(g)), g), c.name
        assert _names(g) == [c.target, c.distractor, "drawer"], c.name
        assert int(g.held) == G.NONE and bool(g.gripper_open)
        rel = _relations(g)
        assert {
            (c.target, "on_table", None),
            (c.distractor, "in_drawer", None),
            (c.distractor, "blocks", "drawer"),
            ("drawer", "drawer_open", None),
        } <= rel, c.name
        assert ((c.target, "in_drawer", None) in rel) == in_drawer[0]  # as drawer.evaluate
        assert ((c.distractor, "in_drawer", None) in rel) == in_drawer[1]
        assert (c.distractor, "on_table", None) not in rel
        _boxes_in_image(drawer, obs)
        edge = T.serialise_edge(np.array([V["pick"], 1, 0]), drawer, g)
        assert T.to_words(edge) == f"<edge> pick {c.distractor} </edge>"


def test_phi_reports_no_blocks_relation_unless_asked():
    """`blocks` encodes the failure rule itself: off by default, on for the ablation."""
    scene = _plug_scene(rect_socket=0)
    assert not any(r[1] == "blocks" for r in _relations(phi[plug](scene)))
    assert ("rectangular", "blocks", "socket_1") in _relations(phi_blocks[plug](scene))


# ----------------------------------------------------------------------------- one predicate


def _settled(task, params, state, qpos):
    """The environment's own evaluation of a state with this qpos (kinematics by the engine)."""
    data = base.forward(params, state.data.replace(qpos=qpos), state.info)
    obs, _, _, info = task.evaluate(params, data, state.info)
    return obs, info


@pytest.fixture(scope="module")
def settle():
    fns = {}
    for task in (plug, drawer):
        params = task.make_params(engine="c", threads=1)
        fns[task.NAME] = params, jax.jit(lambda s, q, t=task, p=params: _settled(t, p, s, q))
    return fns


@pytest.mark.parametrize("offset", [0.0, 0.8, 0.98, 1.02, 1.3])
def test_seated_in_evaluate_iff_inside_socket_in_phi_at_the_threshold(resets, settle, offset):
    """The small charger moved along the strip from socket 0's centre by offset x
    SEAT_XY_TOL: the environment's `seated` and the graph's inside_socket agree."""
    params, fn = settle[plug.NAME]
    state = jax.tree.map(lambda a: a[plug.CONFIG_NAMES.index("seen/A/3s")], resets[plug.NAME])
    lay = plug.layout()
    q = np.asarray(state.data.qpos).copy()
    sx, sy, syaw = q[list(lay.strip_qpos)]
    along = np.array([-np.sin(syaw), np.cos(syaw)])  # the strip's y axis in the world
    centre = np.array([sx, sy]) + plug.socket_y()[0] * along
    adr = lay.charger_qpos[0]
    q[adr : adr + 2] = centre + offset * plug.SEAT_XY_TOL * along
    q[adr + 2] = plug.POCKET_FLOOR
    q[adr + 3 : adr + 7] = np.asarray(spatial.yaw_quat(jnp.float32(syaw)))
    obs, info = fn(state, jnp.asarray(q))
    in_socket = ("small", "inside_socket", "socket_0") in _relations(phi[plug](obs))
    assert bool(info["seated"][0]) == in_socket == (offset < 1.0)


@pytest.mark.parametrize("height", [0.0, 0.5, 0.98, 1.02, 1.5])
def test_in_drawer_in_evaluate_iff_in_drawer_in_phi_at_the_threshold(resets, settle, height):
    """The target lifted inside the tray by height x IN_DRAWER_HEIGHT above its floor."""
    params, fn = settle[drawer.NAME]
    state = jax.tree.map(lambda a: a[0], resets[drawer.NAME])
    lay = drawer.layout()
    tray_pos = np.asarray(state.data.xpos[lay.tray_body])
    tray_rot = np.asarray(state.data.xmat[lay.tray_body]).reshape(3, 3)
    spot = np.array([drawer.OPEN / 2, -0.05, drawer.FLOOR + height * drawer.IN_DRAWER_HEIGHT])
    q = np.asarray(state.data.qpos).copy()
    adr = lay.object_qpos[0]
    q[adr : adr + 3] = tray_pos + tray_rot @ spot
    obs, info = fn(state, jnp.asarray(q))
    in_graph = ("spam", "in_drawer", None) in _relations(phi[drawer](obs))
    assert bool(info["in_drawer"][0]) == in_graph == (height < 1.0)
