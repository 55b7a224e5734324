"""A random-weight System 2 stand-in: propose / predict / value from one decoder over the path.

The three `SearchModels` calls of `base.py`, served by one `vinejax.nn` transformer that
reads the whole history as a right-aligned token row

    instruction, s0, n_0, e_0, n_1, ..., n_d  (+ the edge e_d for predict)

of static length T = I + S + (D + 1) (L + E) (`StandIn.context`). It has the shapes and
the call pattern of the real System 2 model, not its weights: benchmarks use it to cost a
search, and the trained model will build on the same prefill / decode over a KV cache.

    propose: prefill the row, take the J most likely first edge tokens (J distinct
             edges), continue each greedily for E - 1 tokens over a shared KV cache;
             P(e | path) = exp(mean token log-probability); `done` = the edge starts
             with DONE.
    predict: prefill the row with e_d appended, decode the L node tokens greedily;
             `failure` = the node starts with FAIL.
    value:   one forward over the row, a sigmoid head on the last hidden state.

Shapes: n = rows of a call, T = context, I / S = instruction / state tokens,
L / E = node / edge tokens, D = depth limit, J = proposals, d = d_model, V = vocab.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vinejax import nn, optim
from vinejax.system2.base import Path, SearchModels, SearchRoot

DONE, FAIL = 1, 2  # token ids: an edge starting with DONE is `<done>`; a node with FAIL is in F


@dataclasses.dataclass(frozen=True)
class Shapes:
    """Token lengths of one problem's strings and the vocabulary size."""

    instruction: int  # I
    state: int  # S: s0 as tokens
    node: int  # L
    edge: int  # E
    vocab: int  # V


@dataclasses.dataclass(frozen=True)
class StandIn:
    """lm: the decoder (its vocab_size should be shapes.vocab); depth: D, path slots;
    proposals: J edges per propose row; dtype: params, activations and the KV cache."""

    lm: nn.TransformerConfig
    shapes: Shapes
    depth: int
    proposals: int
    dtype: str = "bfloat16"

    @property
    def context(self) -> int:
        """T: the prefix plus D + 1 (node, edge) slots."""
        s = self.shapes
        return s.instruction + s.state + (self.depth + 1) * (s.node + s.edge)


def init_stand_in(key: jax.Array, cfg: StandIn) -> dict:
    """{"lm": transformer params, "value": a d -> 1 dense head}, cast to cfg.dtype."""
    kl, kv = jax.random.split(key)
    params = {
        "lm": nn.init_transformer(kl, cfg.lm),
        "value": nn.init_dense(kv, nn.DenseConfig(cfg.lm.d_model, 1)),
    }
    return optim.cast_floating(params, jnp.dtype(cfg.dtype))


def stand_in_models(cfg: StandIn) -> SearchModels:
    """The three model calls (params=None: pass `init_stand_in`'s params with `replace`)."""
    s, p = cfg.shapes, cfg.proposals

    def propose(params, key, root: SearchRoot, path: Path):
        lm = params["lm"]
        tokens, positions, valid = _sequence(cfg, root, path)
        h, cache, valid = _prefill(cfg, lm, tokens, positions, valid, s.edge)
        lp = jax.nn.log_softmax(nn.lm_logits(lm, cfg.lm, h))
        first_lp, first = jax.lax.top_k(lp, p)  # [n, J]: J distinct first tokens
        rep = lambda x: jnp.repeat(x, p, axis=0)
        # The J continuations of a row share its prefix: copy the cache rather than refill.
        cache = {
            "k": jnp.repeat(cache["k"], p, 1),
            "v": jnp.repeat(cache["v"], p, 1),
            "end": cache["end"],
        }
        edges, rest_lp = _decode(
            cfg, lm, first.reshape(-1), cache, rep(valid), rep(positions[:, -1]), s.edge
        )
        n = path.length.shape[0]
        logp = (first_lp.reshape(-1) + rest_lp * (s.edge - 1)) / s.edge
        edges = edges.reshape(n, p, s.edge)
        return edges, jnp.exp(logp).reshape(n, p), edges[..., 0] == DONE

    def predict(params, root: SearchRoot, path: Path, edge: jax.Array):
        lm = params["lm"]
        tokens, positions, valid = _sequence(cfg, root, path, edge)
        h, cache, valid = _prefill(cfg, lm, tokens, positions, valid, s.node)
        first = jnp.argmax(nn.lm_logits(lm, cfg.lm, h), -1).astype(jnp.int32)
        node, _ = _decode(cfg, lm, first, cache, valid, positions[:, -1], s.node)
        return node, node[:, 0] == FAIL

    def value(params, root: SearchRoot, path: Path):
        tokens, positions, valid = _sequence(cfg, root, path)
        h, _ = nn.apply_transformer(
            params["lm"], cfg.lm, tokens, positions, _row_mask(valid), dtype=jnp.dtype(cfg.dtype)
        )
        logit = nn.apply_dense(params["value"], h[:, -1], out_dtype=jnp.float32)[:, 0]
        return jax.nn.sigmoid(logit)

    return SearchModels(propose, predict, value)


def flops_per_row(cfg: StandIn) -> dict[str, float]:
    """Matmul FLOPs of one row of each call, as executed: {"propose", "predict", "value"}.

    2 FLOPs per multiply-add of the q, k, v, o, gate, up, down and LM-head weights, plus
    4 d per attended slot per layer (q k^T and p v). Attention is dense over every
    cache slot, masked or not, since that is what runs; embedding lookups, norms and
    softmax are not counted. Decoding a step attends over all T + extra slots.
    """
    lm, s, t, p = cfg.lm, cfg.shapes, cfg.context, cfg.proposals
    d, kv = lm.d_model, lm.n_kv_heads * lm.head_dim
    layer = 2 * (2 * d * d + 2 * d * kv + 3 * d * lm.d_ff)  # per token
    token = lambda slots: lm.n_layers * (layer + 4 * d * slots)
    head = 2 * d * lm.vocab_size
    return {
        # prefill T tokens over T + E slots, one head row, J (E - 1) decode steps
        "propose": t * token(t + s.edge) + head + p * (s.edge - 1) * (token(t + s.edge) + head),
        # prefill over T + L slots, one head row, L - 1 decode steps
        "predict": t * token(t + s.node) + head + (s.node - 1) * (token(t + s.node) + head),
        "value": t * token(t) + 2 * d,
    }


# ----------------------------------------------------------------------------- rows and decoding


def _sequence(cfg: StandIn, root: SearchRoot, path: Path, edge: jax.Array | None = None):
    """Right-aligned rows: instruction, s0, n_0, e_0, ..., n_d (and `edge` after n_d).

    Right alignment puts every row's last token at slot T - 1, so decoding appends at the
    same cache slots for all rows. Returns (tokens, positions, valid), all [n, T];
    positions count from the first real token, valid marks the real ones.
    """
    s, n, t = cfg.shapes, path.length.shape[0], cfg.context
    edges = jnp.concatenate([path.edges, jnp.zeros((n, 1, s.edge), path.edges.dtype)], 1)
    real = s.instruction + s.state + path.length * (s.node + s.edge) + s.node  # [n]
    if edge is not None:
        slot = jnp.arange(cfg.depth + 1)[None, :, None] == path.length[:, None, None]
        edges = jnp.where(slot, edge[:, None, :], edges)
        real = real + s.edge
    body = jnp.concatenate([path.nodes, edges], -1).reshape(n, -1)
    prefix = jnp.concatenate([root.instruction, root.state])
    tokens = jnp.concatenate([jnp.broadcast_to(prefix, (n, prefix.shape[0])), body], -1)
    shift = (t - real)[:, None]
    slots = jnp.arange(t)[None, :]
    tokens = jnp.take_along_axis(tokens, (slots - shift) % t, axis=1)
    return tokens, jnp.maximum(slots - shift, 0), slots >= shift


def _row_mask(valid: jax.Array) -> jax.Array:
    """bool[n, T, T]: causal attention restricted to the real tokens of each row."""
    t = valid.shape[1]
    return (jnp.arange(t)[None, :] <= jnp.arange(t)[:, None])[None] & valid[:, None, :]


def _prefill(cfg: StandIn, params, tokens, positions, valid, extra: int):
    """Runs rows [n, T] into a KV cache of T + `extra` slots.

    Returns (last hidden state [n, d], cache, valid bool[n, T + extra]).
    """
    n, t = tokens.shape
    dtype = jnp.dtype(cfg.dtype)
    cache = nn.init_stack_cache(cfg.lm, n, t + extra, dtype)
    valid = jnp.concatenate([valid, jnp.ones((n, extra), bool)], -1)
    mask = (jnp.arange(t + extra)[None, :] <= jnp.arange(t)[:, None])[None] & valid[:, None, :]
    h, cache = nn.apply_transformer(params, cfg.lm, tokens, positions, mask, cache, dtype)
    return h[:, -1], cache, valid


def _decode(cfg: StandIn, params, first, cache, valid, position, steps: int):
    """Greedy continuation of `first` tokens [n] for steps - 1 more tokens over `cache`.

    position: int[n], the position of the last prefilled token of each row.
    Returns (tokens int[n, steps], mean log-probability of tokens 1.. float[n]).
    """
    n, dtype = first.shape[0], jnp.dtype(cfg.dtype)
    start = cache["end"]

    def step(i, carry):
        cache, tok, out, logp = carry
        mask = (jnp.arange(valid.shape[1]) <= start + i)[None, None, :] & valid[:, None, :]
        h, cache = nn.apply_transformer(
            params, cfg.lm, tok[:, None], (position + 1 + i)[:, None], mask, cache, dtype
        )
        lp = jax.nn.log_softmax(nn.lm_logits(params, cfg.lm, h[:, 0]))
        nxt = jnp.argmax(lp, -1).astype(jnp.int32)
        out = jax.lax.dynamic_update_slice(out, nxt[:, None], (0, i + 1))
        return cache, nxt, out, logp + jnp.take_along_axis(lp, nxt[:, None], 1)[:, 0]

    out = jnp.zeros((n, steps), jnp.int32).at[:, 0].set(first)
    init = (cache, first, out, jnp.zeros((n,), jnp.float32))
    _, _, out, logp = jax.lax.fori_loop(0, steps - 1, step, init)
    return out, logp / max(steps - 1, 1)
