"""The System 2 stand-in: KV-cached decoding against full re-forwards, and the SearchModels contract."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import nn
from vinejax.system2 import Path, SearchConfig, SearchRoot, search
from vinejax.system2.standin import (
    Shapes,
    StandIn,
    _decode,
    _prefill,
    _row_mask,
    _sequence,
    flops_per_row,
    init_stand_in,
    stand_in_models,
)
from vinejax.types import replace

SHAPES = Shapes(instruction=3, state=2, node=4, edge=2, vocab=32)
CFG = StandIn(
    nn.TransformerConfig(32, 16, 1, 2, 1, 32), SHAPES, depth=2, proposals=3, dtype="float32"
)


@functools.cache
def stand_in_params():
    """The stand-in's parameters, made on first use: an eager init compiles each of its
    random draws (seconds on a CPU), and every pytest worker imports every test file.
    Eager even when first asked for inside a traced function, so no tracer is cached."""
    with jax.ensure_compile_time_eval():
        return init_stand_in(jax.random.key(0), CFG)


def _problem(length: int, rows: int = 2):
    """A root and `rows` paths of `length` edges with distinct random tokens."""
    ks = jax.random.split(jax.random.key(length + 1), 4)
    tok = lambda k, shape: jax.random.randint(k, shape, 3, SHAPES.vocab, jnp.int32)
    d = CFG.depth
    keep_nodes = (jnp.arange(d + 1) <= length)[None, :, None]
    keep_edges = (jnp.arange(d) < length)[None, :, None]
    path = Path(
        nodes=jnp.where(keep_nodes, tok(ks[0], (rows, d + 1, SHAPES.node)), 0),
        edges=jnp.where(keep_edges, tok(ks[1], (rows, d, SHAPES.edge)), 0),
        length=jnp.full((rows,), length, jnp.int32),
        node_ids=jnp.full((rows, d + 1), -1, jnp.int32),
    )
    root = SearchRoot(
        node=path.nodes[0, 0],
        instruction=tok(ks[2], (SHAPES.instruction,)),
        state=tok(ks[3], (SHAPES.state,)),
    )
    return root, path


def _greedy_without_cache(root, path, steps: int):
    """Reference: re-run the whole row (real tokens only, causal) for every new token."""
    tokens, _, valid = _sequence(CFG, root, path)
    real = int(valid[0].sum())  # all rows have the same length here
    seq = jnp.concatenate([tokens[:, -real:], jnp.zeros((tokens.shape[0], steps), jnp.int32)], 1)

    lm = stand_in_params()["lm"]

    @jax.jit
    def next_token(seq, i):
        # Causal: the zeros after position real + i - 1 do not reach it.
        h, _ = nn.apply_transformer(lm, CFG.lm, seq)
        last = jax.lax.dynamic_index_in_dim(h, real + i - 1, 1, keepdims=False)
        return jnp.argmax(nn.lm_logits(lm, CFG.lm, last), -1).astype(jnp.int32)

    for i in range(steps):
        seq = seq.at[:, real + i].set(next_token(seq, i))
    return np.asarray(seq[:, real:])


def test_cached_greedy_decode_equals_argmax_of_full_reforward():
    root, path = _problem(length=1)  # right-aligned rows with padding in front
    steps = 4
    lm = stand_in_params()["lm"]

    @jax.jit
    def cached(root, path):
        tokens, positions, valid = _sequence(CFG, root, path)
        h, cache, valid = _prefill(CFG, lm, tokens, positions, valid, steps)
        first = jnp.argmax(nn.lm_logits(lm, CFG.lm, h), -1).astype(jnp.int32)
        return _decode(CFG, lm, first, cache, valid, positions[:, -1], steps)[0]

    np.testing.assert_array_equal(cached(root, path), _greedy_without_cache(root, path, steps))


def test_row_mask_hides_padding_and_the_future():
    root, path = _problem(length=0)
    _, _, valid = _sequence(CFG, root, path)
    mask = _row_mask(valid)[0]
    pad = int((~valid[0]).sum())
    assert pad > 0 and not mask[:, :pad].any()
    assert not mask[pad, pad + 1 :].any() and mask[pad:, pad].all()


def test_models_satisfy_the_search_models_shapes():
    root, path = _problem(length=1, rows=3)
    models, params = stand_in_models(CFG), stand_in_params()

    @jax.jit
    def calls(root, path):
        edges, prob, done = models.propose(params, jax.random.key(1), root, path)
        node, failure = models.predict(params, root, path, edges[:, 0])
        return edges, prob, done, node, failure, models.value(params, root, path)

    edges, prob, done, node, failure, value = calls(root, path)
    assert edges.shape == (3, CFG.proposals, SHAPES.edge) and edges.dtype == jnp.int32
    assert prob.shape == done.shape == (3, CFG.proposals) and done.dtype == bool
    assert bool(jnp.all((prob > 0) & (prob <= 1)))
    assert node.shape == (3, SHAPES.node) and failure.shape == (3,)
    assert value.shape == (3,) and bool(jnp.all((value > 0) & (value < 1)))


def test_a_search_runs_on_the_stand_in():
    cfg = SearchConfig(iterations=2, frontier=1, width=CFG.proposals, node_len=4, edge_len=2)
    root, _ = _problem(length=0)
    models = replace(stand_in_models(CFG), params=stand_in_params())
    plan, tree = jax.jit(lambda m, r: search(m, r, jax.random.key(2), cfg))(models, root)
    assert 1 < int(tree.cursor) <= cfg.capacity and 0 <= int(plan.length) <= CFG.depth


def test_flops_grow_with_proposals():
    more = flops_per_row(replace(CFG, proposals=CFG.proposals + 1))
    assert more["propose"] > flops_per_row(CFG)["propose"]
    assert more["value"] == flops_per_row(CFG)["value"]
