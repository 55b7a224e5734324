"""Decoding with the System 2 model: constrained beam search for edges, greedy nodes, and
the `SearchModels` adapters that let `search.py` plan with a trained model.

Edges. Every edge a task can take is one of a few (verb, object, target) triples
(`edge_triples`); for a node, `edge_candidates` lays each out as `text.serialise_edge`
does and marks it valid when
- its verb is one of the task's, with an object role that verb takes (the triples);
- the object (and an insert's socket, a put's drawer) exists in the node;
- a grasp / pick does not name the object already held, nor a charger seated in a
  socket (no edge unplugs);
- an insert names a free socket.
`<edge> <done> </edge>` is always a candidate. Beam search then allows, after a prefix,
exactly the tokens that continue some valid candidate, so every finished beam is a
valid edge; token log-probabilities are renormalised over the allowed tokens, so the
edge probabilities of a node sum to one over its valid edges.

Nodes. Greedy, following the node grammar (`node_allowed`): the layout of
`text.serialise_node`, relations only on listed objects or the gripper, no class listed
twice, `<pad>` after `</node>`; every decoded node fits NODE_LEN.

Shapes: n rows, W beam width (= J proposals), E = EDGE_LEN, L = NODE_LEN, V vocabulary,
C candidate edges of a task.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.envs import base as env_base
from vinejax.envs import registry
from vinejax.scene import graph as G
from vinejax.scene import text
from vinejax.system2 import model as M
from vinejax.system2.base import Path, SearchModels, SearchRoot
from vinejax.types import pytree_dataclass, static_field

# ----------------------------------------------------------------------------- beam search


def masked_log_softmax(logits, allowed):
    """log-probabilities renormalised over allowed tokens; -inf elsewhere (and on rows
    that allow nothing, without NaN)."""
    lp = jax.nn.log_softmax(jnp.where(allowed, logits, -1e30), -1)
    return jnp.where(allowed, lp, -jnp.inf)


def beam_search(step, carry, logits0, allowed, width: int, length: int):
    """Batched beam search with a static width.

    Args:
      step: (carry, parents int[n W], tokens int[n W]) -> (carry, logits float[n W, V]);
        reorders the carry's beams by `parents` (flat row indices), then feeds `tokens`.
      carry: the decoder state of n W beams (row r's beams at r W .. r W + W - 1).
      logits0: float[n, V], logits of the first token (from the prefill).
      allowed: (prefix int[n W, length], i) -> bool[n W, V], tokens allowed at step i after
        prefix[:, :i].
      width, length: W and the number of tokens per sequence.

    Returns:
      tokens int[n, W, length], logp float[n, W] (sum of the chosen tokens' masked
      log-probabilities, best first; -inf for beams holding no allowed sequence) and
      valid bool[n, W].
    """
    n, v = logits0.shape
    w = width
    scores = jnp.where(jnp.arange(w) == 0, 0.0, -jnp.inf)[None].repeat(n, 0)  # one live beam
    logits = jnp.repeat(logits0[:, None], w, 1)
    tokens = jnp.zeros((n, w, length), jnp.int32)
    offsets = (jnp.arange(n) * w)[:, None]

    def body(i, state):
        carry, logits, tokens, scores = state
        ok = allowed(tokens.reshape(n * w, length), i).reshape(n, w, v)
        cand = scores[..., None] + masked_log_softmax(logits, ok)
        best, idx = jax.lax.top_k(cand.reshape(n, w * v), w)
        parent, tok = idx // v, (idx % v).astype(jnp.int32)
        tokens = jnp.take_along_axis(tokens, parent[..., None], 1)
        tokens = tokens.at[:, :, i].set(tok)
        # The last token needs no forward pass.
        carry, new_logits = jax.lax.cond(
            i < length - 1,
            lambda: step(carry, (parent + offsets).reshape(-1), tok.reshape(-1)),
            lambda: (carry, logits.reshape(n * w, v)),
        )
        return carry, new_logits.reshape(n, w, v), tokens, best

    _, _, tokens, scores = jax.lax.fori_loop(0, length, body, (carry, logits, tokens, scores))
    return tokens, scores, scores > -jnp.inf


# ----------------------------------------------------------------------------- edge grammar

_GRASP, _INSERT, _PICK, _PLACE, _PUT = (
    env_base.VERBS.index(v) for v in ("grasp", "insert", "pick", "place", "put")
)
_TARGETS = {"insert": len(G.SOCKETS), "put": len(text.SPOTS)}
_OBJECT_SLOTS = G.GraphConfig().max_objects
if text.node_len(G.GraphConfig()) != text.NODE_LEN:
    raise RuntimeError("decode reads nodes of the default GraphConfig layout")

# token id -> class id (-1: not a class word)
_CLASS_OF_TOKEN = np.full(text.VOCAB_SIZE, -1, np.int32)
_CLASS_OF_TOKEN[text.CLASS_TOKEN] = np.arange(len(G.CLASSES))


def edge_triples(task) -> np.ndarray:
    """int32[C, 3] every (verb, object, target) of the task's grammar, then <done>."""
    task = registry.get(task)
    out = []
    for verb, roles in task.verbs:
        vid = env_base.VERBS.index(verb)
        for obj in roles:
            for target in range(_TARGETS.get(verb, 1)):
                out.append((vid, obj, target))
    out.append((text.DONE, 0, 0))
    return np.array(out, np.int32)


@pytree_dataclass
class NodeFacts:
    """What the edge masks read from a node string (per class: bool[len(CLASSES)])."""

    present: jax.Array  # the class is listed
    held: jax.Array  # int32[] the held class, -1 for none
    occupied: jax.Array  # a socket some object is inside_socket of
    seated: jax.Array  # an object inside_socket of some socket


def node_facts(node) -> NodeFacts:
    """The `NodeFacts` of a node string int[L]; robust to malformed strings (a decoded
    node)."""
    node = jnp.asarray(node)
    sep = jnp.argmax(node == text.SEP)
    sep = jnp.where(jnp.any(node == text.SEP), sep, node.shape[0])
    class_of = jnp.asarray(_CLASS_OF_TOKEN)
    starts = text.HEADER_LEN + text.OBJECT_LEN * jnp.arange(_OBJECT_SLOTS)
    cls = class_of[node[jnp.minimum(starts, node.shape[0] - 1)]]

    def mark(where, classes):
        return (
            jnp.zeros(len(G.CLASSES), bool)
            .at[jnp.where(where & (classes >= 0), classes, len(G.CLASSES))]
            .set(True, mode="drop")
        )

    # "subject inside_socket socket" at positions p - 1, p, p + 1 of the relations
    inside = (jnp.arange(node.shape[0] - 1) > sep) & (node[:-1] == _INSIDE_TOKEN)
    before = jnp.concatenate([jnp.full((1,), text.PAD, node.dtype), node[:-2]])
    return NodeFacts(
        present=mark((starts < sep), cls),
        held=class_of[node[6]],
        occupied=mark(inside, class_of[node[1:]]),
        seated=mark(inside, class_of[before]),
    )


def edge_candidates(task, node, preconditions: bool = False) -> tuple[jax.Array, jax.Array]:
    """(tokens int[C, E], valid bool[C]) of the task's edges from node int[L].

    preconditions: also require what the gripper must hold: a grasp / pick needs an empty
    gripper, an insert / place / put of x needs x held. phi's held object is a geometric
    guess, so a few demonstrated edges break these (0.8% of a 300-episode drawer set,
    none of the plug edges checked); off by default."""
    task = registry.get(task)
    triples = jnp.asarray(edge_triples(task))
    facts = node_facts(node)
    present, held = facts.present, facts.held
    # The one node field serialise_edge reads: which classes are there (by class id,
    # the canonical order, so the first of a role is the one edge_object_class picks).
    classes = jnp.arange(len(G.CLASSES), dtype=jnp.int32)
    graph = dataclasses.replace(_EMPTY_GRAPH, obj_class=classes, obj_valid=present)
    tokens = jax.vmap(lambda e: text.serialise_edge(e, task, graph))(triples)
    obj_class = jax.vmap(lambda e: text.edge_object_class(e, task, graph))(triples)
    verb, target = triples[:, 0], triples[:, 2]
    socket = jnp.asarray(G.SOCKET_CLASSES)[jnp.clip(target, 0, len(G.SOCKETS) - 1)]
    takes = (verb == _GRASP) | (verb == _PICK)
    # an insert needs its socket there and free (no object inside_socket of it); nothing
    # takes a seated charger (no edge unplugs: 0 of 2,328 demonstrated grasps did)
    free = present[socket] & ~facts.occupied[socket]
    taken_ok = (obj_class != held) & ~facts.seated[jnp.maximum(obj_class, 0)]
    # a put names the drawer too: it must be there (a decoded node may leave it out)
    drawer = (verb != _PUT) | present[G.DRAWER_CLASS]
    valid = (obj_class >= 0) & ((verb != _INSERT) | free) & (~takes | taken_ok) & drawer
    if preconditions:
        sets_down = (verb == _INSERT) | (verb == _PLACE) | (verb == _PUT)
        valid = valid & ~(takes & (held >= 0)) & ~(sets_down & (obj_class != held))
    return tokens, valid | (verb == text.DONE)


_n = len(G.CLASSES)
_EMPTY_GRAPH = G.SceneGraph(
    obj_class=np.zeros(_n, np.int32),
    obj_colour=np.zeros(_n, np.int32),
    obj_size=np.zeros(_n, np.int32),
    obj_box=np.zeros((_n, 4), np.int32),
    obj_valid=np.zeros(_n, bool),
    gripper_xy=np.zeros(2, np.int32),
    gripper_open=np.bool_(True),
    held=np.int32(G.NONE),
    rel_subject=np.zeros(1, np.int32),
    rel_predicate=np.zeros(1, np.int32),
    rel_object=np.zeros(1, np.int32),
    rel_valid=np.zeros(1, bool),
)


def prefix_allowed(candidates, valid):
    """The `allowed` function of beam_search for candidate strings [n W, C, E] and valid
    bool[n W, C]: tokens continuing some valid candidate that matches the prefix."""

    def allowed(prefix, i):
        e = candidates.shape[-1]
        before = jnp.arange(e) < i
        match = jnp.all((candidates == prefix[:, None, :]) | ~before, -1) & valid  # [nW, C]
        nxt = jax.lax.dynamic_index_in_dim(candidates, i, 2, keepdims=False)  # [nW, C]
        hits = jax.nn.one_hot(nxt, text.VOCAB_SIZE, dtype=bool) & match[..., None]
        return jnp.any(hits, 1)

    return allowed


# ----------------------------------------------------------------------------- model decoding


def decode_edges(
    params,
    cfg: M.Config,
    task,
    state: M.DecodeState,
    logits0,
    node,
    width: int,
    preconditions=False,
):
    """Beam search of `width` edges after each row's history, from its prefill.

    state: the rows' history prefilled (`M.prefill`, EDGE_LEN free slots), ending with the
    node the edge leaves; logits0 float[n, V] there; node int[n, L] (that node). Returns
    (tokens int[n, W, E], logp float[n, W], valid bool[n, W]), best first.
    """
    e = text.EDGE_LEN
    cands, cvalid = jax.vmap(lambda x: edge_candidates(task, x, preconditions))(node)
    state = M.take_rows(state, jnp.repeat(jnp.arange(node.shape[0]), width))

    def step(carry, parents, tokens):
        carry, h = M.decode_step(params, cfg, M.take_rows(carry, parents), tokens)
        return carry, h.logits

    allowed = prefix_allowed(jnp.repeat(cands, width, 0), jnp.repeat(cvalid, width, 0))
    return beam_search(step, state, logits0, allowed, width, e)


# ----------------------------------------------------------------------------- node grammar
#
# A node string is `text.serialise_node`'s layout: a 7-token header (<node> gripper X Y
# open|closed held class|none), up to O objects of 7 tokens (class colour size X Y X Y),
# <sep>, up to R relations (subject predicate [object]: the object only for binary
# predicates), </node>. Greedy decoding follows it with a small state machine, so every
# decoded node has the layout and fits NODE_LEN; no object class is listed twice, a box's
# hi bins are >= its lo bins, relations name only the gripper or objects the node lists,
# the gripper is the subject of `holding` alone, once, of the held object, a binary
# relation never relates an object to itself, and relations come in phi's order:
# (subject, predicate, object) ids strictly increasing, so none is repeated. (The
# argument kinds of other predicates, and that a held object has closed fingers and its
# `gripper holding` relation, are left to the model: `text.parse_node` checks them.)

_HEADER, _OBJECTS, _RELATIONS, _ENDED = range(4)
_MAX_RELATIONS = G.GraphConfig().max_relations


def _token_set(ids) -> np.ndarray:
    out = np.zeros(text.VOCAB_SIZE, bool)
    out[np.asarray(ids)] = True
    return out


_X, _Y = _token_set(text.X_TOKEN), _token_set(text.Y_TOKEN)
_HEADER_SETS = np.stack(
    [
        _token_set([text.NODE]),
        _token_set([text.ID["gripper"]]),
        _X,
        _Y,
        _token_set([text.ID["open"], text.ID["closed"]]),
        _token_set([text.ID["held"]]),
        _token_set(list(text.CLASS_TOKEN) + [text.ID["none"]]),
    ]
)
_OBJECT_SETS = np.stack(
    [
        np.zeros(text.VOCAB_SIZE, bool),  # the class: from the state (unlisted classes)
        _token_set(text.COLOUR_TOKEN),
        _token_set(text.SIZE_TOKEN),
        _X,
        _Y,
        _X,
        _Y,
    ]
)
_PREDICATES = _token_set(text.PREDICATE_TOKEN)
_BINARY = np.zeros(text.VOCAB_SIZE, bool)  # token id -> binary predicate
_BINARY[np.asarray(text.PREDICATE_TOKEN)] = [
    G.PREDICATE_ARGS[p][1] is not None for p in G.PREDICATES
]
_GRIPPER_TOKEN = np.int32(text.ID["gripper"])
_REFERENT_OF_TOKEN = np.full(text.VOCAB_SIZE, -1, np.int32)  # token id -> referent id
_REFERENT_OF_TOKEN[np.asarray(text.REFERENT_TOKEN)] = np.arange(len(G.REFERENTS))
_PREDICATE_OF_TOKEN = np.full(text.VOCAB_SIZE, -1, np.int32)  # token id -> predicate id
_PREDICATE_OF_TOKEN[np.asarray(text.PREDICATE_TOKEN)] = np.arange(len(G.PREDICATES))
_LAST_PREDICATE = len(G.PREDICATES) - 1
_HOLDING_TOKEN = np.int32(text.PREDICATE_TOKEN[G.PREDICATES.index("holding")])
_INSIDE_TOKEN = np.int32(text.PREDICATE_TOKEN[G.PREDICATES.index("inside_socket")])
_BIN_OF_TOKEN = np.full(text.VOCAB_SIZE, -1, np.int32)  # x or y bin of a coordinate word
_BIN_OF_TOKEN[np.asarray(text.X_TOKEN)] = np.arange(len(text.X_TOKEN))
_BIN_OF_TOKEN[np.asarray(text.Y_TOKEN)] = np.arange(len(text.Y_TOKEN))
if list(np.asarray(text.REFERENT_TOKEN)[: len(G.CLASSES)]) != list(text.CLASS_TOKEN):
    raise RuntimeError("decode's node grammar reads class words as relation referents")


@pytree_dataclass
class NodeGrammar:
    """Where each of n rows is in its node string: phase (_HEADER, _OBJECTS, _RELATIONS,
    _ENDED) int32[n], position in the header / object / relation int32[n], objects or
    relations so far int32[n], the last predicate is binary bool[n], classes listed
    bool[n, len(CLASSES)], the held class int32[n] (-1 none), the lo bins of the current
    box int32[n, 2], `holding` said bool[n], the (subject, predicate, object) ids of the last finished relation int32[n, 3] (-1 none;
    object -1 for a unary one) and of the one being written int32[n, 3]."""

    phase: jax.Array
    pos: jax.Array
    count: jax.Array
    binary: jax.Array
    listed: jax.Array
    held: jax.Array
    lo: jax.Array
    holding: jax.Array
    last: jax.Array
    current: jax.Array


def node_grammar(n: int) -> NodeGrammar:
    """The state of n rows before a node's first token."""
    z, no = jnp.zeros((n,), jnp.int32), jnp.zeros((n,), bool)
    listed = jnp.zeros((n, len(G.CLASSES)), bool)
    none = jnp.full((n, 3), -1, jnp.int32)
    return NodeGrammar(z, z, z, no, listed, z - 1, jnp.zeros((n, 2), jnp.int32), no, none, none)


def node_allowed(g: NodeGrammar) -> jax.Array:
    """bool[n, V]: the tokens the grammar allows next."""
    v = jnp.arange(text.VOCAB_SIZE)
    class_tokens = jnp.asarray(text.CLASS_TOKEN)
    classes = jnp.zeros((g.listed.shape[0], text.VOCAB_SIZE), bool).at[:, class_tokens]
    header = jnp.asarray(_HEADER_SETS)[jnp.minimum(g.pos, 6)]
    unlisted = classes.set(~g.listed & (g.count < _OBJECT_SLOTS)[:, None])
    # a box's hi bins (positions 5, 6) are at least its lo bins (3, 4)
    bin_ = jnp.asarray(_BIN_OF_TOKEN)[None]
    lo = jnp.where(g.pos == 5, g.lo[:, 0], jnp.where(g.pos == 6, g.lo[:, 1], -1))[:, None]
    objects = jnp.where(
        (g.pos == 0)[:, None],
        unlisted | (v == text.SEP),
        jnp.asarray(_OBJECT_SETS)[g.pos] & (bin_ >= lo),
    )
    referents = classes.set(g.listed)
    rows = jnp.arange(g.held.shape[0])
    held_listed = (g.held >= 0) & g.listed[rows, jnp.maximum(g.held, 0)]
    gripper_ok = held_listed & ~g.holding
    # phi's order: a subject no earlier than the last one, and the last one again only
    # while a later predicate can follow it
    ref = jnp.asarray(_REFERENT_OF_TOKEN)[None]
    last_s, last_p, last_o = g.last[:, :1], g.last[:, 1:2], g.last[:, 2:]
    in_order = (ref > last_s) | ((ref == last_s) & (last_p < _LAST_PREDICATE))
    subject = (
        (referents | ((v == _GRIPPER_TOKEN) & gripper_ok[:, None]))
        & in_order
        & (g.count < _MAX_RELATIONS)[:, None]
    )
    # a binary predicate needs an object other than the subject, and after the same
    # (subject, predicate) one later than the last object
    s_cur = g.current[:, :1]
    gripper = s_cur[:, 0] == G.GRIPPER  # the relation being written is the gripper's
    ids = jnp.arange(len(G.CLASSES))[None]
    same_subject = s_cur == last_s
    others = g.listed & (ids != s_cur)
    any_other = others.any(1, keepdims=True)
    any_later = (others & (ids > last_o)).any(1, keepdims=True)
    pred = jnp.asarray(_PREDICATE_OF_TOKEN)[None]
    binary = jnp.asarray(_BINARY)[None]
    pred_ok = (~binary | any_other) & (
        ~same_subject | (pred > last_p) | ((pred == last_p) & binary & any_later)
    )
    predicate = jnp.where(
        gripper[:, None], v == _HOLDING_TOKEN, _PREDICATES & (v != _HOLDING_TOKEN) & pred_ok
    )
    held_token = jnp.asarray(text.CLASS_TOKEN)[jnp.maximum(g.held, 0)][:, None]
    repeat = same_subject & (g.current[:, 1:2] == last_p)
    obj_ok = (ref != s_cur) & (~repeat | (ref > last_o))
    obj = jnp.where(gripper[:, None], v == held_token, referents & obj_ok)
    relations = jnp.select(
        [(g.pos == 0)[:, None], (g.pos == 1)[:, None]],
        [subject | (v == text.END_NODE), predicate],
        obj,
    )
    phase = g.phase[:, None]
    return jnp.select(
        [phase == _HEADER, phase == _OBJECTS, phase == _RELATIONS],
        [header, objects, relations],
        jnp.broadcast_to(v == text.PAD, header.shape),
    )


def node_grammar_step(g: NodeGrammar, tok) -> NodeGrammar:
    """The state after each row's token int[n] (one the grammar allowed)."""
    rows = jnp.arange(tok.shape[0])
    in_header, in_objects, in_relations = (g.phase == p for p in (_HEADER, _OBJECTS, _RELATIONS))
    # header: 7 fixed positions, then the objects
    header_done = in_header & (g.pos == 6)
    # objects: <sep> at an object's start ends them; the class of a new object is listed
    sep = in_objects & (g.pos == 0) & (tok == text.SEP)
    new_object = in_objects & (g.pos == 0) & ~sep
    cls = jnp.asarray(_CLASS_OF_TOKEN)[tok]
    listed = g.listed.at[rows, jnp.where(new_object, cls, len(G.CLASSES))].set(True, mode="drop")
    object_done = in_objects & (g.pos == 6)
    # relations: </node> at a relation's start ends the node; a unary predicate ends its
    # relation, a binary one after its object
    end = in_relations & (g.pos == 0) & (tok == text.END_NODE)
    binary = jnp.where(in_relations & (g.pos == 1), jnp.asarray(_BINARY)[tok], g.binary)
    relation_done = in_relations & (((g.pos == 1) & ~binary) | (g.pos == 2))
    held = jnp.where(in_header & (g.pos == 6), jnp.asarray(_CLASS_OF_TOKEN)[tok], g.held)
    bin_ = jnp.asarray(_BIN_OF_TOKEN)[tok]
    lo = jnp.stack(
        [
            jnp.where(in_objects & (g.pos == 3), bin_, g.lo[:, 0]),
            jnp.where(in_objects & (g.pos == 4), bin_, g.lo[:, 1]),
        ],
        1,
    )
    subject_now = in_relations & (g.pos == 0) & ~end
    holding = g.holding | (in_relations & (g.pos == 1) & (tok == _HOLDING_TOKEN))
    ref, pred = jnp.asarray(_REFERENT_OF_TOKEN)[tok], jnp.asarray(_PREDICATE_OF_TOKEN)[tok]
    current = jnp.stack(
        [
            jnp.where(subject_now, ref, g.current[:, 0]),
            jnp.where(in_relations & (g.pos == 1), pred, g.current[:, 1]),
            jnp.where(
                subject_now, -1, jnp.where(in_relations & (g.pos == 2), ref, g.current[:, 2])
            ),
        ],
        1,
    )
    last = jnp.where(relation_done[:, None], current, g.last)
    phase = jnp.select(
        [header_done, sep, end, g.phase == _ENDED],
        [_OBJECTS, _RELATIONS, _ENDED, _ENDED],
        g.phase,
    )
    pos = jnp.where(header_done | sep | object_done | relation_done | end, 0, g.pos + 1)
    count = jnp.where(sep, 0, g.count + (object_done | relation_done))
    return NodeGrammar(phase, pos, count, binary, listed, held, lo, holding, last, current)


def _greedy(logits, grammar: NodeGrammar):
    """int32[n]: the most likely token the grammar allows after each row's tokens so far."""
    return jnp.argmax(jnp.where(node_allowed(grammar), logits, -jnp.inf), -1).astype(jnp.int32)


@pytree_dataclass
class NodeDecoding:
    """decode_node's output for n rows: node int[n, L]; value float[n], V at its
    `</node>`; failure float[n], the edge's failure logit at its `</edge>`; read: the
    prefill's Heads at the body positions asked for ([n, R]; None unless asked); calls:
    int32[], the model calls of the decoding loop."""

    node: jax.Array
    value: jax.Array
    failure: jax.Array
    read: M.Heads | None
    calls: jax.Array


def decode_node(
    params, cfg: M.Config, instruction, s0, body, draft=None, block: int = 4, read=None
) -> NodeDecoding:
    """Greedy node after each row's history (ending with an edge).

    Stops once every row has closed its node (the rest of each slot is `<pad>`), so a
    short node costs its own length, not NODE_LEN steps.
    With a draft int[n, L] (the parent node: an edge changes few of its tokens) decoding
    is speculative: each call feeds `block` tokens, greedy's next one and the draft's
    guesses of those after it at the same place, and keeps the guesses greedy would have
    chosen, up to the first it would not. The node is greedy's either way, up to the
    float rounding of a `block`-token call against one-token calls.
    read: body positions int[n, R] whose prefill Heads to return (`M.prefill`)."""
    extra = node_slots(block if draft is not None else 1)
    state, heads, *at = M.prefill(params, cfg, instruction, s0, body, extra, read)
    node, value, calls = continue_node(params, cfg, state, heads.logits, draft, block)
    return NodeDecoding(node, value, heads.failure, at[0] if at else None, calls)


def node_slots(block: int) -> int:
    """The free cache slots `continue_node` needs to decode a node `block` tokens a call."""
    return text.NODE_LEN + (block if block > 1 else 0)


def continue_node(params, cfg: M.Config, state: M.DecodeState, logits, draft=None, block=4):
    """`decode_node`'s decoding from rows already fed their history: state with
    `node_slots(block)` free slots (`node_slots(1)` without a draft), logits float[n, V]
    at the last token. Returns (node int[n, L], V at its `</node>` float[n], calls int32[])."""
    n, length = logits.shape[0], text.NODE_LEN
    if draft is None or block <= 1:
        return _one_token_a_call(params, cfg, state, logits)
    if draft.shape != (n, length):
        raise ValueError(f"draft has shape {draft.shape}; expected ({n}, {length})")
    return _drafted(params, cfg, state, logits, draft, block)


def _one_token_a_call(params, cfg: M.Config, state: M.DecodeState, logits):
    """Plain greedy decoding from a prefilled state: (node, value, calls)."""
    n, length = logits.shape[0], text.NODE_LEN

    def step(carry):
        i, state, logits, out, grammar, value = carry
        tok = _greedy(logits, grammar)
        out = out.at[:, i].set(tok)
        state, h = M.decode_step(params, cfg, state, tok)
        value = jnp.where(tok == text.END_NODE, h.value, value)
        return i + 1, state, h.logits, out, node_grammar_step(grammar, tok), value

    init = (
        jnp.int32(0),
        state,
        logits,
        jnp.zeros((n, length), jnp.int32),  # <pad>
        node_grammar(n),
        jnp.zeros((n,), jnp.float32),
    )
    running = lambda c: (c[0] < length) & ~jnp.all(c[4].phase == _ENDED)
    calls, _, _, out, _, value = jax.lax.while_loop(running, step, init)
    return out, value, calls


def _drafted(params, cfg: M.Config, state: M.DecodeState, logits, draft, block: int):
    """Speculative greedy decoding from a prefilled state (`block` free slots beyond the
    node's): per row, `count` tokens are out and `nxt` is greedy's next; a call feeds nxt
    and the draft's block - 1 tokens after it and keeps `kept`. (node, value, calls)."""
    n, length = logits.shape[0], text.NODE_LEN
    state = M.per_row_ends(state)
    rows = jnp.arange(n)
    guess = jnp.pad(draft.astype(jnp.int32), ((0, 0), (0, block)))  # <pad> past the draft
    active = lambda count, grammar: (count < length) & (grammar.phase != _ENDED)

    def step(carry):
        state, nxt, grammar, out, count, value, calls = carry
        on = active(count, grammar)
        ahead = jnp.take_along_axis(guess, count[:, None] + 1 + jnp.arange(block - 1), 1)
        fed = jnp.where(on[:, None], jnp.concatenate([nxt[:, None], ahead], 1), text.PAD)
        state, h = M.decode_block(params, cfg, state, fed)
        # greedy's choice after each fed token, under the grammar the tokens before lead to
        # (past a guess greedy would not have made, the states are never used)
        after, choice, g = [], [], grammar
        for j in range(block):
            g = node_grammar_step(g, fed[:, j])
            after.append(g)
            choice.append(_greedy(h.logits[:, j], g))
        choice = jnp.stack(choice, 1)
        agreed = jnp.sum(jnp.cumprod(choice[:, :-1] == fed[:, 1:], 1), 1)
        kept = jnp.where(on, jnp.minimum(agreed + 1, length - count), 0)
        last = jnp.maximum(kept - 1, 0)
        moved = lambda new, old: jnp.where(
            (kept > 0).reshape((n,) + (1,) * (old.ndim - 1)), new[last, rows], old
        )
        grammar = jax.tree.map(moved, jax.tree.map(lambda *a: jnp.stack(a), *after), grammar)
        keep = jnp.arange(block)[None] < kept[:, None]
        cols = jnp.where(keep, count[:, None] + jnp.arange(block), length)  # length: dropped
        out = out.at[rows[:, None], cols].set(fed, mode="drop")
        closed = keep & (fed == text.END_NODE)
        value = jnp.where(closed.any(1), jnp.sum(jnp.where(closed, h.value, 0.0), 1), value)
        state = M.keep_first(state, block, kept)
        return state, choice[rows, last], grammar, out, count + kept, value, calls + 1

    grammar = node_grammar(n)
    init = (
        state,
        _greedy(logits, grammar),
        grammar,
        jnp.zeros((n, length), jnp.int32),  # <pad>
        jnp.zeros((n,), jnp.int32),
        jnp.zeros((n,), jnp.float32),
        jnp.int32(0),
    )
    running = lambda c: jnp.any(active(c[4], c[2]))
    _, _, _, out, _, value, calls = jax.lax.while_loop(running, step, init)
    return out, value, calls


# ----------------------------------------------------------------------------- SearchModels


def path_body(path: Path, edge: jax.Array | None = None) -> jax.Array:
    """int[n, T] fixed-slot body n_0 e_0 ... n_d of each path (and `edge` after n_d), up to
    the node slot of `path.max_length` (D without one).

    Path slots past `length` hold zeros = `<pad>`, which the model does not see."""
    edges = jnp.concatenate([path.edges, jnp.zeros_like(path.edges[:, :1])], 1)
    if edge is not None:
        at = jnp.arange(edges.shape[1])[None, :, None] == path.length[:, None, None]
        edges = jnp.where(at, edge[:, None, :], edges)
    deepest = path.nodes.shape[1] - 1 if path.max_length is None else path.max_length
    nodes, edges = path.nodes[:, : deepest + 1], edges[:, : deepest + 1]
    pairs = jnp.concatenate([nodes, edges], -1).reshape(nodes.shape[0], -1)
    return pairs if edge is not None else pairs[:, : -edges.shape[-1]]


def _leaf_worth(worth, fail, taken, overflow):
    """A leaf's value: its worth (V at its last node, or P(<done>) for a `<done>` leaf)
    times the chance that every edge on the way works.

    The predicted nodes are the likeliest outcomes of their edges, successes where an
    edge mostly works; V there assumes the edge worked. P(no failure) comes from the
    failure logits `fail` float[n, D] at each edge's `</edge>`, over the `taken` ones
    (without it a 30%-success push scored 1.0). A path past the context is worth 0."""
    survival = jnp.exp(jnp.sum(jnp.where(taken, jax.nn.log_sigmoid(-fail), 0.0), 1))
    return jnp.where(overflow, 0.0, survival * worth)


def fit_context(cfg: M.Config, body: jax.Array):
    """A fixed-slot body in the model's context: its visible tokens moved to the front and
    cut to cfg.max_len (the longest history a training row holds) when the slots are more.

    Fixed slots leave most of a short path `<pad>` (a root shows ~50 of 560), and every
    prefill and cached decoding step pays for each slot; the model reads the same tokens
    at the same positions either way (positions count visible tokens only). Returns
    (body int[n, <= max_len], where int[n, T]: each input slot's index in it, -1 for a
    `<pad>`, overflow bool[n]: rows whose history is longer than the context, which the
    model has never been trained to read)."""
    n, t = body.shape
    if t <= cfg.max_len:
        return body, jnp.where(body != text.PAD, jnp.arange(t), -1), jnp.zeros((n,), bool)
    compacted, where = M.compact(body, cfg.max_len)
    return compacted, where, jnp.sum(body != text.PAD, 1) > cfg.max_len


def _edge_ends_in_body(edges, node_len: int, where):
    """int[n, D]: where each edge's `</edge>` of a fixed-slot body went in its fitted body
    (`fit_context`'s where [n, T]); 0 for edge slots past the path."""
    ends = jnp.clip(M.fixed_edge_ends(edges, node_len), 0, where.shape[1] - 1)
    return jnp.maximum(jnp.take_along_axis(where, ends, 1), 0)


@pytree_dataclass
class LeafPrefill:
    """Paths run into the KV cache, as propose hands them to predict (its `context`).

    state: the paths' decode state ([n] rows, `free` empty slots); fail float[n, D]: the
    failure logits at each path edge's `</edge>` (slots past `length`: any number);
    visible int[n]: the path's tokens (what the context must hold); overflow bool[n]: the
    path is longer than the context (`fit_context`)."""

    state: M.DecodeState
    fail: jax.Array
    visible: jax.Array
    overflow: jax.Array
    free: int = static_field()


def prefill_paths(params, cfg: M.Config, instruction, s0, path: Path, extra: int):
    """(LeafPrefill with `extra` free slots, Heads at each path's last token [n])."""
    fixed = path_body(path)
    body, where, overflow = fit_context(cfg, fixed)
    read = _edge_ends_in_body(path.edges, path.nodes.shape[-1], where)
    state, last, at = M.prefill(params, cfg, instruction, s0, body, extra, read)
    visible = jnp.sum(fixed != text.PAD, 1)
    return LeafPrefill(state, at.failure, visible, overflow, extra), last


# min_edge_prob for planning: well below the share of any choice the demonstrations make
# (balanced schedules of 2-6 paths a configuration), well above edges they never show
PLAN_MIN_EDGE_PROB = 0.05


def search_models(
    cfg: M.Config,
    task,
    proposals: int,
    state_stats: dict | None = None,
    params=None,
    preconditions: bool = False,
    min_edge_prob: float = 0.0,
    draft_block: int = 4,
) -> SearchModels:
    """The three SearchModels calls served by the System 2 model of `cfg` for `task`.

    propose: constrained beam search of `proposals` edges, P(e | path) = exp(logp) (over
      valid edges), done = `<done>`, valid = the beam holds a valid edge; and its prefill
      of the paths as the context for predict (`LeafPrefill`);
    predict: greedy next node; failure = sigmoid(failure head at the edge's `</edge>`)
      > 0.5; after `<done>`, the node itself and no failure; and the extended path's
      value as `value` gives it, read while feeding the edge and decoding the node (V at
      the child's `</node>`; a child that never closes is worth 0), so the search makes
      no value call for the children. Given propose's prefill it feeds each child's edge
      after its leaf's cached path; called on its own, it prefills the paths first;
    value:   V at the `</node>` of the path's last node (for a `<done>` leaf, the LM's
      P(<done> | path), the chance that stopping there completes the task), times the
      chance that no edge of the path fails, prod_j (1 - sigmoid(failure at e_j)).
    Paths are read through the model's context (`fit_context`): one longer than it takes
    no proposal, predicts a failure and is worth 0.
    root.state is the raw s0 (normalised here with `state_stats`); preconditions: see
    `edge_candidates`; min_edge_prob: proposals below this P(e | path) are invalid, all
    but the most probable (the data's support: see `propose`); draft_block: predict
    decodes the node speculatively with the parent as the draft, `draft_block` tokens a
    call (`decode_node`; 1: one token a call; on an H200 predict took 12.0, 8.2, 9.0 and
    11.5 ms at one problem with 1, 4, 8 and 16: `bench/search_parts.py`).
    """
    if not 0.0 <= min_edge_prob < 1.0:
        raise ValueError(f"min_edge_prob={min_edge_prob!r}; expected a number in [0, 1)")
    if draft_block < 1:
        raise ValueError(f"draft_block={draft_block!r}; expected a positive number of tokens")
    task = registry.get(task)

    def rows(root: SearchRoot, n: int):
        instruction = jnp.broadcast_to(root.instruction, (n, root.instruction.shape[-1]))
        s0 = M.normalise_state(state_stats, jnp.asarray(root.state, jnp.float32))
        return instruction, jnp.broadcast_to(s0, (n, s0.shape[-1]))

    def propose(params, key, root: SearchRoot, path: Path):
        del key  # beam search is deterministic
        n = path.length.shape[0]
        node = path.nodes[jnp.arange(n), path.length]
        leaves, last = prefill_paths(params, cfg, *rows(root, n), path, text.EDGE_LEN)
        tokens, logp, valid = decode_edges(
            params, cfg, task, leaves.state, last.logits, node, proposals, preconditions
        )
        valid = valid & ~leaves.overflow[:, None]
        done = tokens[..., 1] == text.DONE_TOKEN
        # An edge the demonstrators (almost) never take after this path has no data
        # behind the node the world model predicts for it nor behind V there, and both
        # come out as if the usual edge had been taken (a second charger "inserted" into
        # a taken socket scored V = 0.996). Keeping to the data's support is the offline
        # RL remedy; the best beam always stays, so no leaf loses all its proposals.
        prob = jnp.exp(logp)
        valid = valid & ((prob >= min_edge_prob) | (jnp.arange(proposals) == 0))
        # the leaves' prefill goes on to predict, which feeds each child's edge after it
        return tokens, jnp.where(valid, prob, 0.0), done, valid, leaves

    def predict(params, root: SearchRoot, path: Path, edge, leaves=None, leaf=None):
        n, e = edge.shape
        slots = e + node_slots(draft_block)
        if leaves is None:  # called on its own: prefill the paths here, a row a child
            leaves, _ = prefill_paths(params, cfg, *rows(root, n), path, slots)
            leaf, state = jnp.arange(n), leaves.state
        else:
            state = M.take_rows(M.add_free_slots(leaves.state, slots - leaves.free), leaf)
        state, h = M.decode_block(params, cfg, state, edge)
        # The edge's heads are those `value` reads on the child's path besides V at the
        # child's `</node>`, which the node's decoding reads: the failure logit at its
        # `</edge>` (the last token, whose logits begin the node) and P(<done>) at `<edge>`.
        rows_ = jnp.arange(n)
        edge_end = jnp.argmax(edge == text.END_EDGE, 1)
        fail_edge = h.failure[rows_, edge_end]
        parent = path.nodes[rows_, path.length]
        node, value, _ = continue_node(
            params, cfg, state, h.logits[rows_, edge_end], parent, draft_block
        )
        # After `<done>` the scene stays as it is: D_sys2's (n_K, <done>, n_K).
        done = edge[:, 1] == text.DONE_TOKEN
        node = jnp.where(done[:, None], parent, node)
        # a history past the context cannot be read: its child is pruned as a failure
        visible = leaves.visible[leaf] + jnp.sum(edge != text.PAD, 1)
        failure = ((fail_edge > 0.0) | (visible > cfg.max_len)) & ~done
        p_done = jax.nn.softmax(h.logits[:, 0])[:, text.DONE_TOKEN]
        slot = jnp.arange(path.edges.shape[1])[None, :]
        worth = _leaf_worth(
            jnp.where(done, p_done, value),
            jnp.where(slot == path.length[:, None], fail_edge[:, None], leaves.fail[leaf]),
            taken=slot < (path.length + 1 - done)[:, None],
            overflow=visible + jnp.where(done, 0, jnp.sum(node != text.PAD, 1)) > cfg.max_len,
        )
        return node, failure, worth

    def value(params, root: SearchRoot, path: Path):
        n = path.length.shape[0]
        instruction, s0 = rows(root, n)
        # A `<done>` leaf is worth what stopping there is worth. Demonstrators say `<done>`
        # exactly when the task is complete, so the LM's P(<done> | path) estimates that;
        # V of the node would be the worth of going on (a premature `<done>` after a good
        # first edge would score as high as the whole plan).
        last_edge = path.edges[jnp.arange(n), jnp.maximum(path.length - 1, 0)]
        done = (path.length > 0) & (last_edge[:, 1] == text.DONE_TOKEN)
        upto = path.length - done  # the last real node
        nodes = jnp.where(
            (jnp.arange(path.nodes.shape[1]) <= upto[:, None])[..., None], path.nodes, 0
        )
        edges = jnp.where(
            (jnp.arange(path.edges.shape[1]) < path.length[:, None])[..., None], path.edges, 0
        )
        # ... n_upto [<done>]
        fixed = path_body(Path(nodes, edges, upto, path.node_ids, path.max_length))
        body, where, overflow = fit_context(cfg, fixed)
        heads = M.apply_model(params, cfg, instruction, s0, body)
        t = jnp.arange(body.shape[1])
        node_end = jnp.argmax(jnp.where(body == text.END_NODE, t, -1), 1)
        edge_open = jnp.argmax((body != text.PAD) & (t > node_end[:, None]), 1)
        rows_ = jnp.arange(n)
        p_done = jax.nn.softmax(heads.logits[rows_, edge_open])[:, text.DONE_TOKEN]
        ends = _edge_ends_in_body(edges, path.nodes.shape[-1], where)
        return _leaf_worth(
            jnp.where(done, p_done, heads.value[rows_, node_end]),
            heads.failure[rows_[:, None], ends],
            taken=jnp.arange(edges.shape[1])[None, :] < upto[:, None],  # edges a node follows
            overflow=overflow,
        )

    return SearchModels(propose, predict, value, params)
