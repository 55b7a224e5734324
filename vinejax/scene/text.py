"""One closed vocabulary for instructions, nodes and edges; serialise and parse.

Token ids are positions in the ordered word list WORDS (never a hash), so they are
stable across processes and checkpoints; a test pins the list.

Layouts (words; `<pad>` fills each string to its fixed length):

    node         <node> gripper X Y open|closed held CLASS|none
                 (CLASS COLOUR SIZE X Y X Y)*            one per object, sorted by class
                 <sep> (SUBJECT PREDICATE [OBJECT])*     sorted (subject, predicate, object)
                 </node>
    edge         <edge> VERB OBJECT [ARGUMENT...] </edge>   or   <edge> <done> </edge>
    instruction  <instr> insert CHARGER+ </instr>   (plug: the instructed chargers)
                 <instr> put TARGET drawer close drawer </instr>   (drawer)

X / Y are image bins x0.. / y0.. (a box is x_lo y_lo x_hi y_hi). Edge words per verb:
`grasp small`, `insert small socket_1` (plug: objects are CHARGERS indices, insert's
target a socket); `pick can`, `place can table`, `push box`, `put spam drawer centre`,
`put spam drawer beside`, `close drawer` (drawer: objects are drawer.OBJECTS indices
= target, distractor, drawer, rendered as the node's actual class; put's target 0 is
the drawer centre, 1 beside the distractor). So an edge needs the node it starts from
to be rendered and parsed, and both functions take it.

Serialisation (`serialise_node`, `serialise_edge`) is jit- and vmap-friendly: fixed
shapes, each slot's tokens compacted to the front. Parsing is host-side and validates:
a malformed or inconsistent string raises ValueError naming the bad token and its
position.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.envs import base, registry
from vinejax.envs.task import Many, One, Task
from vinejax.scene import graph as G

SPECIALS = (
    "<pad>",
    "<bos>",
    "<eos>",
    "<instr>",
    "</instr>",
    "<node>",
    "</node>",
    "<edge>",
    "</edge>",
    "<done>",
    "<sep>",
)
SPOTS = ("centre", "beside")  # put's target: drawer centre (0), beside the distractor (1)
X_BINS = tuple(f"x{i}" for i in range(G.MAX_BINS))
Y_BINS = tuple(f"y{i}" for i in range(G.MAX_BINS))
WORDS = (
    SPECIALS
    + G.CLASSES
    + ("gripper", "table", "none", "held", "open", "closed")
    + G.COLOURS
    + G.SIZES
    + G.PREDICATES
    + base.VERBS
    + SPOTS
    + X_BINS
    + Y_BINS
)
if len(set(WORDS)) != len(WORDS):
    raise RuntimeError("the vocabulary has a repeated word")
VOCAB_SIZE = len(WORDS)
ID = {w: i for i, w in enumerate(WORDS)}
PAD, BOS, EOS, INSTR, END_INSTR, NODE, END_NODE, EDGE, END_EDGE, DONE_TOKEN, SEP = (
    ID[w] for w in SPECIALS
)


def vocabulary_digest() -> str:
    """sha256 of the ordered word list: changes exactly when some token id changes."""
    return hashlib.sha256("\n".join(WORDS).encode()).hexdigest()


_ids = lambda words: np.array([ID[w] for w in words], np.int32)
CLASS_TOKEN = _ids(G.CLASSES)
REFERENT_TOKEN = _ids(G.REFERENTS)
COLOUR_TOKEN = _ids(G.COLOURS)
SIZE_TOKEN = _ids(G.SIZES)
PREDICATE_TOKEN = _ids(G.PREDICATES)
VERB_TOKEN = _ids(base.VERBS + ("<done>",))
X_TOKEN, Y_TOKEN = _ids(X_BINS), _ids(Y_BINS)

HEADER_LEN, OBJECT_LEN, RELATION_LEN = 7, 7, 3


def node_len(cfg: G.GraphConfig = G.GraphConfig()) -> int:
    """Token length of a node string: header, O objects, <sep>, R relations, </node>."""
    return _node_len(cfg.max_objects, cfg.max_relations)


def _node_len(max_objects: int, max_relations: int) -> int:
    return HEADER_LEN + OBJECT_LEN * max_objects + 1 + RELATION_LEN * max_relations + 1


NODE_LEN = node_len()
DONE = len(base.VERBS)  # the verb id of the terminal edge <done>
EDGE_LEN = 6  # <edge> put spam drawer beside </edge>
INSTR_LEN = 7  # <instr> put spam drawer close drawer </instr>
_GRASP, _INSERT, _PICK, _PLACE, _PUSH, _PUT, _CLOSE = range(len(base.VERBS))
# arguments after the object per verb (and <done>): insert socket, place table, put drawer spot
EXTRA_ARGS = np.array([0, 1, 0, 1, 0, 2, 0, 0], np.int32)


def _roles(task: Task) -> np.ndarray:
    """int32[len(CLASSES)]: the task object role each class plays (-1: none an edge names)."""
    local = dict(zip(task.classes, task.roles))
    return np.array([local.get(c, -1) for c in G.CLASSES], np.int32)


def _compact(tokens: jax.Array, mask: jax.Array, length: int) -> jax.Array:
    """The masked tokens moved to the front in order, <pad> after: int32[length]."""
    pos = jnp.where(mask, jnp.cumsum(mask) - 1, length)
    return jnp.full(length, PAD, jnp.int32).at[pos].set(tokens.astype(jnp.int32), mode="drop")


_canonical = jax.jit(G.canonical)  # parse builds one graph per call: one compile per (O, R)


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(xs))


# ----------------------------------------------------------------------------- words


def from_words(text: str) -> np.ndarray:
    """int32[n] token ids of whitespace-separated words; an unknown word raises."""
    out = []
    for pos, word in enumerate(text.split()):
        if word not in ID:
            raise ValueError(f"unknown word {word!r} at position {pos}")
        out.append(ID[word])
    return np.array(out, np.int32)


def _words(tokens) -> list[str]:
    tokens = np.asarray(tokens)
    if tokens.ndim != 1:
        raise ValueError(f"expected a 1-D token array, got shape {tokens.shape}")
    out = []
    for pos, t in enumerate(tokens.tolist()):
        if not 0 <= t < VOCAB_SIZE:
            raise ValueError(
                f"unknown token id {t} at position {pos}; vocabulary size {VOCAB_SIZE}"
            )
        out.append(WORDS[t])
    return out


def to_words(tokens) -> str:
    """Space-separated words of token ids [n], <pad> left out."""
    return " ".join(w for w in _words(tokens) if w != "<pad>")


# ----------------------------------------------------------------------------- node


def serialise_node(graph: G.SceneGraph) -> jax.Array:
    """int32[node_len] tokens of a scene graph (canonicalised first); jit/vmap-friendly."""
    g = G.canonical(graph)
    length = _node_len(g.max_objects, g.max_relations)
    header = jnp.stack(
        [
            jnp.int32(NODE),
            jnp.int32(ID["gripper"]),
            jnp.asarray(X_TOKEN)[g.gripper_xy[0]],
            jnp.asarray(Y_TOKEN)[g.gripper_xy[1]],
            jnp.where(g.gripper_open, ID["open"], ID["closed"]),
            jnp.int32(ID["held"]),
            jnp.where(g.held >= 0, jnp.asarray(CLASS_TOKEN)[g.held], ID["none"]),
        ]
    )
    box = g.obj_box
    objects = jnp.stack(
        [
            jnp.asarray(CLASS_TOKEN)[g.obj_class],
            jnp.asarray(COLOUR_TOKEN)[g.obj_colour],
            jnp.asarray(SIZE_TOKEN)[g.obj_size],
            jnp.asarray(X_TOKEN)[box[:, 0]],
            jnp.asarray(Y_TOKEN)[box[:, 1]],
            jnp.asarray(X_TOKEN)[box[:, 2]],
            jnp.asarray(Y_TOKEN)[box[:, 3]],
        ],
        axis=1,
    )
    relations = jnp.stack(
        [
            jnp.asarray(REFERENT_TOKEN)[g.rel_subject],
            jnp.asarray(PREDICATE_TOKEN)[g.rel_predicate],
            jnp.asarray(REFERENT_TOKEN)[jnp.maximum(g.rel_object, 0)],
        ],
        axis=1,
    )
    v = g.rel_valid
    rel_mask = jnp.stack([v, v, v & (g.rel_object != G.NONE)], axis=1)
    one = jnp.ones(1, bool)
    tokens = jnp.concatenate(
        [
            header,
            objects.reshape(-1),
            jnp.array([SEP]),
            relations.reshape(-1),
            jnp.array([END_NODE]),
        ]
    )
    mask = jnp.concatenate(
        [
            jnp.ones(HEADER_LEN, bool),
            jnp.repeat(g.obj_valid, OBJECT_LEN),
            one,
            rel_mask.reshape(-1),
            one,
        ]
    )
    return _compact(tokens, mask, length)


class _Text(NamedTuple):
    """Words of a token string being parsed, and what it is (for error messages)."""

    what: str
    words: list


def _text(tokens, what: str) -> _Text:
    return _Text(what, _words(tokens))


def _word(t: _Text, pos: int) -> str:
    return t.words[pos] if pos < len(t.words) else "<end>"


def _fail(t: _Text, pos: int, expected: str, why: str = ""):
    why = f" ({why})" if why else ""
    raise ValueError(
        f"{t.what}: unexpected {_word(t, pos)!r} at position {pos}{why}; expected {expected}"
    )


def _take(t: _Text, pos: int, allowed, expected: str, why: str = "") -> str:
    w = _word(t, pos)
    if w not in allowed:
        _fail(t, pos, expected, why)
    return w


def _end(t: _Text, pos: int, closer: str) -> None:
    """Only <pad> may follow the closing token (at pos - 1)."""
    for p in range(pos, len(t.words)):
        if t.words[p] != "<pad>":
            _fail(t, p, "<pad>", f"after {closer}")


def _bin(t: _Text, pos: int, axis: str, bins: int) -> int:
    words = X_BINS if axis == "x" else Y_BINS
    w = _take(t, pos, words, f"an {axis} bin ({axis}0..{axis}{bins - 1})")
    b = words.index(w)
    if b >= bins:
        _fail(
            t, pos, f"an {axis} bin in {axis}0..{axis}{bins - 1}", f"out of range for {bins} bins"
        )
    return b


def parse_node(tokens, cfg: G.GraphConfig = G.GraphConfig()) -> G.SceneGraph:
    """The (canonical) SceneGraph of a node string int32[n] (trailing <pad> allowed).

    Raises ValueError naming the token and position for: an unknown token, a missing
    <node> / <sep> / </node>, a word of the wrong kind, a bin out of range or a box with
    lo > hi, a repeated object or relation, too many objects or relations for cfg, a
    relation of the wrong arity or on an object not in the node, and a held object or a
    `holding` relation inconsistent with the node (phi holds an object only between closed
    fingers, and says so with `gripper holding X`).
    """
    t = _text(tokens, "node")
    _take(t, 0, ("<node>",), "'<node>'")
    _take(t, 1, ("gripper",), "'gripper'")
    gx, gy = _bin(t, 2, "x", cfg.bins), _bin(t, 3, "y", cfg.bins)
    grip = _take(t, 4, ("open", "closed"), "'open' or 'closed'")
    _take(t, 5, ("held",), "'held'")
    held_word = _take(t, 6, G.CLASSES + ("none",), "a class or 'none'")
    pos = HEADER_LEN

    objects = {}  # class id -> (colour, size, box)
    while _word(t, pos) != "<sep>":
        start = pos
        name = _take(t, pos, G.CLASSES, "an object class or '<sep>'")
        cls = G.CLASSES.index(name)
        if cls in objects:
            _fail(t, pos, "a class not yet in the node or '<sep>'", "repeated object")
        if len(objects) == cfg.max_objects:
            _fail(t, pos, "'<sep>'", f"more than max_objects={cfg.max_objects} objects")
        colour = G.COLOURS.index(_take(t, pos + 1, G.COLOURS, "a colour word"))
        size = G.SIZES.index(_take(t, pos + 2, G.SIZES, "a size word"))
        box = [_bin(t, pos + 3 + i, "xy"[i % 2], cfg.bins) for i in range(4)]
        for axis in range(2):
            if box[axis + 2] < box[axis]:
                _fail(
                    t, start + 5 + axis, f"a bin >= {_word(t, start + 3 + axis)!r}", "box lo > hi"
                )
        objects[cls] = (colour, size, box)
        pos += OBJECT_LEN
    pos += 1

    held = G.NONE
    if held_word != "none":
        held = G.CLASSES.index(held_word)
        if held not in objects:
            _fail(t, 6, "'none' or a class of the node", "held object not in the node")
        if held not in G.GRASPABLE:
            _fail(t, 6, "'none' or a graspable class", "not graspable")
        if grip == "open":  # phi holds an object only between closed fingers
            _fail(t, 6, "'none' (the gripper is open)", "held with the gripper open")

    present = tuple(G.CLASSES[c] for c in objects)
    relations = []
    while _word(t, pos) != "</node>":
        if _word(t, pos) in ("<pad>", "<end>"):
            _fail(t, pos, "'</node>'", "missing </node>")
        subject_word = _take(t, pos, G.REFERENTS, "a relation subject or '</node>'")
        pred_word = _take(
            t, pos + 1, G.PREDICATES, "a predicate", f"after subject {subject_word!r}"
        )
        subject_kind, object_kind = G.PREDICATE_ARGS[pred_word]
        subject = G.REFERENTS.index(subject_word)
        _check_argument(t, pos, subject, subject_kind, objects, pred_word, present)
        obj = G.NONE
        if object_kind is not None:
            obj_word = _take(
                t,
                pos + 2,
                G.CLASSES,
                f"an object of the node ({', '.join(present)})",
                f"{pred_word} takes an object",
            )
            obj = G.CLASSES.index(obj_word)
            _check_argument(t, pos + 2, obj, object_kind, objects, pred_word, present)
            if obj == subject:
                _fail(t, pos + 2, "an object other than the subject", f"{pred_word} on itself")
            if pred_word == "holding" and obj != held:
                _fail(t, pos + 2, repr(held_word), "holding disagrees with the held object")
        triple = (subject, G.PREDICATES.index(pred_word), obj)
        if triple in relations:
            _fail(t, pos, "a relation not yet in the node", "repeated relation")
        if len(relations) == cfg.max_relations:
            _fail(t, pos, "'</node>'", f"more than max_relations={cfg.max_relations} relations")
        relations.append(triple)
        pos += 2 if object_kind is None else 3
    if held != G.NONE and (G.GRIPPER, G.PREDICATES.index("holding"), held) not in relations:
        _fail(t, pos, f"'gripper holding {held_word}'", "a held object without its relation")
    _end(t, pos + 1, "</node>")
    return _graph(cfg, (gx, gy), grip == "open", held, objects, relations)


def _check_argument(t: _Text, pos, referent, kind, objects, pred, present):
    if kind == "gripper":
        if referent != G.GRIPPER:
            _fail(t, pos, "'gripper'", f"the subject of {pred}")
        return
    if referent == G.GRIPPER:
        _fail(t, pos, "an object", f"{pred} does not take the gripper")
    if referent not in objects:
        _fail(t, pos, f"an object of the node ({', '.join(present)})", "not in the node")
    if kind == "socket" and referent not in G.SOCKET_CLASSES:
        _fail(t, pos, "a socket", f"{pred} takes a socket")
    if kind == "drawer" and referent != G.DRAWER_CLASS:
        _fail(t, pos, "'drawer'", f"{pred} is a state of the drawer")


def _graph(cfg, gripper_xy, gripper_open, held, objects, relations) -> G.SceneGraph:
    o, r = cfg.max_objects, cfg.max_relations
    cls = np.zeros(o, np.int32)
    colour, size = np.zeros(o, np.int32), np.zeros(o, np.int32)
    box, valid = np.zeros((o, 4), np.int32), np.zeros(o, bool)
    for i, (c, (col, sz, b)) in enumerate(objects.items()):
        cls[i], colour[i], size[i], box[i], valid[i] = c, col, sz, b, True
    rel = np.zeros((r, 3), np.int32)
    rel_valid = np.zeros(r, bool)
    for i, triple in enumerate(relations):
        rel[i], rel_valid[i] = triple, True
    return _canonical(
        G.SceneGraph(
            obj_class=jnp.asarray(cls),
            obj_colour=jnp.asarray(colour),
            obj_size=jnp.asarray(size),
            obj_box=jnp.asarray(box),
            obj_valid=jnp.asarray(valid),
            gripper_xy=jnp.asarray(gripper_xy, jnp.int32),
            gripper_open=jnp.asarray(gripper_open),
            held=jnp.asarray(held, jnp.int32),
            rel_subject=jnp.asarray(rel[:, 0]),
            rel_predicate=jnp.asarray(rel[:, 1]),
            rel_object=jnp.asarray(rel[:, 2]),
            rel_valid=jnp.asarray(rel_valid),
        )
    )


# ----------------------------------------------------------------------------- edges


def edge_object_class(edge, task, node: G.SceneGraph) -> jax.Array:
    """int32[]: the class of the node object an edge names (-1 if the node lacks it)."""
    role = jnp.asarray(_roles(registry.get(task)))[node.obj_class]
    hit = node.obj_valid & (role == jnp.asarray(edge)[1])
    return jnp.where(jnp.any(hit), node.obj_class[jnp.argmax(hit)], -1)


def check_edge(edge, task, node: G.SceneGraph) -> None:
    """Host-side: raise ValueError naming the bad verb, object or target of an edge."""
    task = registry.get(task)
    verb, obj, target = (int(x) for x in np.asarray(edge))
    if verb == DONE:
        return
    if verb not in task.verb_ids:
        known = ", ".join(v for v, _ in task.verbs)
        raise ValueError(
            f"verb {verb} in edge {(verb, obj, target)} is not a {task.name} verb ({known})"
        )
    vname = base.VERBS[verb]
    takes = task.verb_objects(verb)
    if obj not in takes:
        allowed = ", ".join(f"{i} ({task.objects[i]})" for i in takes)
        raise ValueError(f"object {obj} of edge {(verb, obj, target)}; {vname} takes {allowed}")
    if int(edge_object_class(edge, task, node)) < 0:
        raise ValueError(
            f"object {obj} ({task.objects[obj]}) of edge {(verb, obj, target)} is not in the node"
        )
    targets = {_INSERT: range(len(G.SOCKETS)), _PUT: range(len(SPOTS))}.get(verb, range(1))
    if target not in targets:
        raise ValueError(
            f"target {target} of edge {(verb, obj, target)}; {vname} takes {list(targets)}"
        )
    if verb == _INSERT and not bool(
        jnp.any(node.obj_valid & (node.obj_class == G.SOCKET_CLASSES[target]))
    ):
        raise ValueError(f"socket {target} of edge {(verb, obj, target)} is not in the node")


def serialise_edge(edge, task, node: G.SceneGraph) -> jax.Array:
    """int32[EDGE_LEN] tokens of edge (verb, object, target) int32[3] from node; jit-friendly.

    The verb DONE gives `<edge> <done> </edge>`. Outside jit a bad edge raises (`check_edge`);
    under jit an edge must be valid for the task and node (parse_edge checks the result).
    """
    if _concrete(edge, node):
        check_edge(edge, task, node)
    edge = jnp.asarray(edge, jnp.int32)
    verb, target = edge[0], edge[2]
    extra = jnp.asarray(EXTRA_ARGS)[verb]
    second = jnp.select(
        [verb == _INSERT, verb == _PLACE, verb == _PUT],
        [
            jnp.asarray(CLASS_TOKEN)[jnp.asarray(G.SOCKET_CLASSES)[jnp.clip(target, 0, 2)]],
            jnp.int32(ID["table"]),
            jnp.int32(ID["drawer"]),
        ],
        jnp.int32(PAD),
    )
    spot = jnp.asarray(_ids(SPOTS))[jnp.clip(target, 0, len(SPOTS) - 1)]
    obj_class = edge_object_class(edge, task, node)
    tokens = jnp.stack(
        [
            jnp.int32(EDGE),
            jnp.asarray(VERB_TOKEN)[verb],
            jnp.asarray(CLASS_TOKEN)[jnp.maximum(obj_class, 0)],
            second,
            spot,
            jnp.int32(END_EDGE),
        ]
    )
    mask = jnp.stack([True, True, verb != DONE, extra >= 1, extra >= 2, True])
    return _compact(tokens, mask, EDGE_LEN)


def parse_edge(tokens, task, node: G.SceneGraph) -> np.ndarray:
    """int32[3] (verb, object, target) of an edge string from node; DONE for `<done>`.

    Raises ValueError naming the token and position for an unknown or foreign verb, an
    object not in the node or not one the verb takes, a wrong argument, a missing </edge>.
    """
    task = registry.get(task)
    t = _text(tokens, "edge")
    _take(t, 0, ("<edge>",), "'<edge>'")
    verbs = tuple(v for v, _ in task.verbs)
    verb_word = _take(
        t, 1, verbs + ("<done>",), f"a {task.name} verb ({', '.join(verbs)}) or '<done>'"
    )
    if verb_word == "<done>":
        _take(t, 2, ("</edge>",), "'</edge>'", "missing </edge>")
        _end(t, 3, "</edge>")
        return np.array([DONE, 0, 0], np.int32)
    verb = base.VERBS.index(verb_word)
    classes = np.asarray(node.obj_class)[np.asarray(node.obj_valid)]
    role = _roles(task)
    allowed = tuple(G.CLASSES[c] for c in classes if role[c] in task.verb_objects(verb))
    present = ", ".join(G.CLASSES[c] for c in classes)
    obj_word = _take(t, 2, G.CLASSES, f"an object of the node ({present})")
    if G.CLASSES.index(obj_word) not in classes:
        _fail(t, 2, f"an object of the node ({present})", "not in the node")
    if obj_word not in allowed:
        _fail(t, 2, f"one of {', '.join(allowed) or 'nothing'}", f"{verb_word} cannot take it")
    obj = int(role[G.CLASSES.index(obj_word)])
    target, pos = 0, 3
    if verb == _INSERT:
        sockets = tuple(G.CLASSES[c] for c in classes if c in G.SOCKET_CLASSES)
        sock = _take(t, 3, G.SOCKETS, f"a socket of the node ({', '.join(sockets)})")
        if sock not in sockets:
            _fail(t, 3, f"a socket of the node ({', '.join(sockets)})", "not in the node")
        target, pos = G.SOCKETS.index(sock), 4
    elif verb == _PLACE:
        _take(t, 3, ("table",), "'table'")
        pos = 4
    elif verb == _PUT:
        _take(t, 3, ("drawer",), "'drawer'")
        if G.DRAWER_CLASS not in classes:
            _fail(t, 3, f"the drawer of the node ({present})", "not in the node")
        target, pos = SPOTS.index(_take(t, 4, SPOTS, "'centre' or 'beside'")), 5
    _take(t, pos, ("</edge>",), "'</edge>'", "missing </edge>")
    _end(t, pos + 1, "</edge>")
    return np.array([verb, obj, target], np.int32)


# ----------------------------------------------------------------------------- instructions


@dataclasses.dataclass(frozen=True)
class Instruction:
    """What an instruction asks: the task and the objects it names (plug: the chargers to
    insert, in CHARGERS order; drawer: the target can)."""

    task: str
    objects: tuple[str, ...]


def instruction(task, config) -> np.ndarray:
    """int32[INSTR_LEN] instruction tokens of a configuration (name or id) of task: its
    instruction grammar (`Task.instruction`) with the slots filled by `Task.instructed`."""
    task = registry.get(task)
    fill = iter(task.instructed(task.config(config)))
    words = []
    for slot in task.instruction:
        if isinstance(slot, One):
            words.append(next(fill))
        elif isinstance(slot, Many):
            words.extend(fill)
        else:
            words.append(slot)
    ids = _ids(["<instr>"] + words + ["</instr>"])
    if len(ids) > INSTR_LEN:
        raise ValueError(f"instruction {words} is longer than INSTR_LEN={INSTR_LEN}")
    return np.concatenate([ids, np.full(INSTR_LEN - len(ids), PAD, np.int32)])


def instructions(task) -> np.ndarray:
    """int32[n_configs, INSTR_LEN]: instruction tokens per configuration id (index under jit)."""
    task = registry.get(task)
    return np.stack([instruction(task, i) for i in range(len(task.configs))])


def parse_instruction(tokens, task) -> Instruction:
    """The Instruction of an instruction string; ValueError names a bad token and position."""
    task = registry.get(task)
    t = _text(tokens, "instruction")
    _take(t, 0, ("<instr>",), "'<instr>'")
    named, pos = [], 1
    for slot in task.instruction:
        if isinstance(slot, One):
            named.append(_take(t, pos, slot.words, f"{slot.noun} ({', '.join(slot.words)})"))
            pos += 1
        elif isinstance(slot, Many):
            first = len(named)
            while _word(t, pos) != "</instr>" or len(named) == first:
                w = _take(t, pos, slot.words, f"{slot.noun} ({', '.join(slot.words)})")
                if len(named) > first and slot.words.index(w) <= slot.words.index(named[-1]):
                    _fail(t, pos, f"{slot.noun} after {named[-1]!r} in their order", "out of order")
                named.append(w)
                pos += 1
        else:
            _take(t, pos, (slot,), f"{slot!r}")
            pos += 1
    _take(t, pos, ("</instr>",), "'</instr>'", "missing </instr>")
    _end(t, pos + 1, "</instr>")
    return Instruction(task=task.name, objects=tuple(named))
