"""The System 2 model: one transformer over instruction, s0 and the node/edge history,
with an LM head (proposals and world model), a value head and a failure head.

Sequence (DESIGN.md, System 2), in the closed vocabulary of `vinejax.scene.text`:

    [instruction] [s0 as S state tokens] <node> n_0 </node> <edge> e_0 </edge> <node> n_1 ...

The prefix (instruction + state tokens) attends bidirectionally; the body is causal.
Every string keeps its fixed-size slot (NODE_LEN, EDGE_LEN) with `<pad>` after its
closing token, and `<pad>` is not a token to the model: it is never attended to and
takes no rotary position (positions count the visible tokens). So a row with its
padding removed ("compacted", what training feeds to save length) and the same row in
fixed slots (what the search's `Path` holds) give the same outputs at every visible
token, and decoding may write `<pad>` into the KV cache without changing anything.

Heads, at every position t of the body:
- logits[t]: the next visible token after t (P(e_k | ...) on edges, P(n_k+1 | ...) on nodes);
- value[t] = sigmoid(.): read at each `</node>`, V(n_k | z, l, s0), the success probability;
- failure[t] (a logit): read at each `</edge>`, whether the node the edge leads to is in
  the failure set F: the edge's risk. The world model decodes the likeliest next node, so
  a 30%-success push comes out as the pushed scene and V there as if it had worked; the
  search needs the chance that it does not (`decode.search_models`). V is never trained
  on failure nodes (first-exit targets stop there), so a head of its own learns it, from
  the terminal flags of D_sys2.

Shapes: B rows, I = INSTR_LEN, S = state tokens, P = I + S, T body tokens, V vocabulary,
d = d_model, C = cache slots.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import nn
from vinejax.envs import registry
from vinejax.scene import text
from vinejax.types import pytree_dataclass

# s0 of every family fits one state width (shorter observations are zero-padded), so one
# model can serve several families.
STATE_DIM = max(t.obs_dim for t in registry.families())


@dataclasses.dataclass(frozen=True)
class Config:
    """Model sizes. The default (`TINY`) trains on two CPU cores; `SMALL` trains on a GPU
    in minutes and still plans on a CPU; `LARGE` is for a GPU only."""

    d_model: int = 64
    n_layers: int = 2
    n_heads: int = 4
    n_kv_heads: int = 2
    d_ff: int = 192
    state_tokens: int = 2  # S: s0 enters as S embedded tokens
    state_dim: int = STATE_DIM
    max_len: int = 1024  # T of a training row: the longest compacted history it may hold
    dtype: str = "float32"  # activations and KV cache (params stay float32)
    attention_impl: str | None = "xla"
    # nn.TransformerConfig.unroll_cached: decoding reads each layer's own cache buffer in
    # place (32 steps at 256 rows on a CPU 2-3x faster, the same plans; longer compiles)
    unroll_cached: bool = True

    def __post_init__(self):
        for name in ("d_model", "n_layers", "n_heads", "n_kv_heads", "d_ff", "state_tokens"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"Config.{name}={value!r}; expected an int >= 1")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model={self.d_model} is not a multiple of n_heads={self.n_heads}")
        if self.max_len < text.NODE_LEN + text.EDGE_LEN:
            raise ValueError(
                f"Config.max_len={self.max_len} cannot hold one node and edge "
                f"({text.NODE_LEN + text.EDGE_LEN} tokens)"
            )

    @property
    def lm(self) -> nn.TransformerConfig:
        return nn.TransformerConfig(
            vocab_size=text.VOCAB_SIZE,
            d_model=self.d_model,
            n_layers=self.n_layers,
            n_heads=self.n_heads,
            n_kv_heads=self.n_kv_heads,
            d_ff=self.d_ff,
            attention_impl=self.attention_impl,
            unroll_cached=self.unroll_cached,
        )

    @property
    def prefix_len(self) -> int:
        return text.INSTR_LEN + self.state_tokens


TINY = Config()
SMALL = Config(d_model=128, n_layers=4, n_heads=4, n_kv_heads=2, d_ff=384)
LARGE = Config(
    d_model=512,
    n_layers=8,
    n_heads=8,
    n_kv_heads=4,
    d_ff=1536,
    state_tokens=4,
    max_len=1024,
    dtype="bfloat16",
)
SIZES = {"tiny": TINY, "small": SMALL, "large": LARGE}


@pytree_dataclass
class Heads:
    """Model outputs at a set of positions [...]: logits [..., V] (next visible token),
    value [...] in [0, 1], failure [...] (a logit)."""

    logits: jax.Array
    value: jax.Array
    failure: jax.Array


def init_model(key: jax.Array, cfg: Config) -> dict:
    kl, ks, kv, kf = jax.random.split(key, 4)
    return {
        "lm": nn.init_transformer(kl, cfg.lm),
        "state": nn.init_dense(ks, nn.DenseConfig(cfg.state_dim, cfg.state_tokens * cfg.d_model)),
        "value": nn.init_dense(kv, nn.DenseConfig(cfg.d_model, 1)),
        "failure": nn.init_dense(kf, nn.DenseConfig(cfg.d_model, 1)),
    }


def normalise_state(stats: dict | None, s0: jax.Array) -> jax.Array:
    """s0 [..., obs_dim] -> (s0 - mean) / std with the training set's statistics."""
    if stats is None:
        return s0
    return (s0 - stats["mean"]) / stats["std"]


# ----------------------------------------------------------------------------- the forward pass


def _prefix(params, cfg: Config, instruction, s0, dtype):
    """Embedded prefix [B, P, d] and its visibility [B, P]."""
    b, dim = s0.shape
    if instruction.shape != (b, text.INSTR_LEN):
        raise ValueError(
            f"instruction has shape {instruction.shape}; expected ({b}, {text.INSTR_LEN})"
        )
    if dim > cfg.state_dim:
        raise ValueError(f"s0 has {dim} features; the model takes at most {cfg.state_dim}")
    s0 = jnp.pad(s0.astype(jnp.float32), ((0, 0), (0, cfg.state_dim - dim)))
    state = nn.apply_dense(params["state"], s0).reshape(b, cfg.state_tokens, cfg.d_model)
    x = jnp.concatenate([nn.apply_embed(params["lm"]["embed"], instruction), state], 1)
    visible = jnp.concatenate([instruction != text.PAD, jnp.ones((b, cfg.state_tokens), bool)], 1)
    return x.astype(dtype), visible


def _mask(visible_keys, n_queries: int, query_start, prefix_len: int):
    """bool[B, Tq, C]: a query at slot q sees visible keys k <= q and the whole prefix.
    query_start: the first query's slot, int32[] or each row's int32[B]."""
    q = jnp.asarray(query_start)[..., None, None] + jnp.arange(n_queries)[:, None]
    k = jnp.arange(visible_keys.shape[1])[None, None, :]
    return ((k <= q) | (k < prefix_len)) & visible_keys[:, None, :]


def _heads(params, cfg: Config, hidden) -> Heads:
    value = nn.apply_dense(params["value"], hidden, out_dtype=jnp.float32)[..., 0]
    failure = nn.apply_dense(params["failure"], hidden, out_dtype=jnp.float32)[..., 0]
    logits = nn.lm_logits(params["lm"], cfg.lm, hidden).astype(jnp.float32)
    return Heads(logits=logits, value=jax.nn.sigmoid(value), failure=failure)


def _check_tokens(name: str, tokens) -> None:
    """Shape and dtype always; the id range too where the values are known (not traced):
    an out-of-range id would otherwise be clamped by the embedding lookup, silently."""
    if tokens.ndim != 2 or not jnp.issubdtype(tokens.dtype, jnp.integer):
        raise ValueError(f"{name} must be int tokens [B, T]; got {tokens.dtype}{tokens.shape}")
    if isinstance(tokens, jax.core.Tracer):
        return
    ids = np.asarray(tokens)  # numpy: under a trace, jnp indexing of a constant is traced too
    bad = np.argwhere((ids < 0) | (ids >= text.VOCAB_SIZE))
    if len(bad):
        row, pos = bad[0]
        raise ValueError(
            f"{name}: unknown token id {int(ids[row, pos])} at row {row}, position {pos}; "
            f"vocabulary size {text.VOCAB_SIZE}"
        )


def _run(params, cfg: Config, instruction, s0, body, cache):
    """Prefix + body through the stack; the cache (if any) has exactly their slots."""
    _check_tokens("body", body)
    _check_tokens("instruction", instruction)
    dtype = jnp.dtype(cfg.dtype)
    x_pre, vis_pre = _prefix(params, cfg, instruction, s0, dtype)
    x = jnp.concatenate([x_pre, nn.apply_embed(params["lm"]["embed"], body, dtype)], 1)
    visible = jnp.concatenate([vis_pre, body != text.PAD], 1)
    positions = jnp.maximum(jnp.cumsum(visible, 1) - 1, 0)
    mask = _mask(visible, x.shape[1], 0, cfg.prefix_len)
    h, cache = nn.apply_stack(params["lm"]["layers"], cfg.lm, x, positions, mask, cache)
    h = nn.apply_norm(params["lm"]["final_norm"], cfg.lm.norm_cfg, h)
    return h, visible, positions, cache


def apply_model(params, cfg: Config, instruction, s0, body) -> Heads:
    """Full forward pass. instruction int[B, I], s0 float[B, <= state_dim] (normalised),
    body int[B, T] (fixed slots or compacted). Returns Heads at every body position [B, T]."""
    h, _, _, _ = _run(params, cfg, instruction, s0, body, None)
    return _heads(params, cfg, h[:, cfg.prefix_len :])


# ----------------------------------------------------------------------------- KV-cached decoding


@pytree_dataclass
class DecodeState:
    """A batch of rows being extended one token at a time.

    cache: the stack's KV cache (`nn.init_stack_cache`: k, v [L, B, Hkv, C, Dh] or L
      buffers [B, Hkv, C, Dh], end: the next slot, int32[] or each row's int32[B]);
    keys: bool[B, C], which cache slots hold visible tokens;
    position: int32[B], the rotary position the next visible token takes.
    """

    cache: dict
    keys: jax.Array
    position: jax.Array


def prefill(params, cfg: Config, instruction, s0, body, extra: int, read=None):
    """Runs rows into a KV cache with `extra` free slots for decoding.

    Returns (state, Heads at each row's last visible token [B]): the heads that choose
    the first decoded token; with `read` int[B, R] (body positions), also the Heads
    there [B, R], what a full forward pass would read at them.
    """
    b, t = body.shape
    # The rows attend to their own slots only; the free slots are added afterwards (an
    # S-slot cache would make every prefill query score `extra` empty slots too).
    cache = nn.init_stack_cache(cfg.lm, b, cfg.prefix_len + t, jnp.dtype(cfg.dtype))
    h, visible, positions, cache = _run(params, cfg, instruction, s0, body, cache)
    last = jnp.argmax(jnp.where(visible, jnp.arange(visible.shape[1]), -1), 1)
    h_last = h[jnp.arange(b), last]
    state = DecodeState(cache=cache, keys=visible, position=positions[jnp.arange(b), last] + 1)
    state = add_free_slots(state, extra)
    if read is None:
        return state, _heads(params, cfg, h_last)
    h_read = h[jnp.arange(b)[:, None], cfg.prefix_len + read]
    return state, _heads(params, cfg, h_last), _heads(params, cfg, h_read)


def _feed(params, cfg: Config, state: DecodeState, tokens) -> tuple[DecodeState, jax.Array]:
    """tokens int[B, T] at each row's next T slots -> (state, final hidden [B, T, d])."""
    end = state.cache["end"]
    visible = tokens != text.PAD
    if end.ndim:
        write = lambda keys, new, e: jax.lax.dynamic_update_slice(keys, new, (e,))
        keys = jax.vmap(write)(state.keys, visible, end)
    else:
        keys = jax.lax.dynamic_update_slice(state.keys, visible, (0, end))
    # visible tokens take the next positions in order; a `<pad>` takes none
    positions = state.position[:, None] + jnp.cumsum(visible, 1) - visible
    x = nn.apply_embed(params["lm"]["embed"], tokens, jnp.dtype(cfg.dtype))
    mask = _mask(keys, tokens.shape[1], end, cfg.prefix_len)
    h, cache = nn.apply_stack(params["lm"]["layers"], cfg.lm, x, positions, mask, state.cache)
    h = nn.apply_norm(params["lm"]["final_norm"], cfg.lm.norm_cfg, h)
    return DecodeState(cache=cache, keys=keys, position=state.position + visible.sum(1)), h


def decode_step(params, cfg: Config, state: DecodeState, tokens) -> tuple[DecodeState, Heads]:
    """Feeds one token per row (int[B]) at the next cache slot. A `<pad>` is written but
    stays invisible and takes no position. Returns (state, Heads at the fed tokens [B])."""
    state, h = _feed(params, cfg, state, tokens[:, None])
    return state, _heads(params, cfg, h[:, 0])


def decode_block(params, cfg: Config, state: DecodeState, tokens) -> tuple[DecodeState, Heads]:
    """Feeds T tokens per row (int[B, T]) at its next T cache slots, each seeing those
    before it (`<pad>` as in decode_step). Returns (state, Heads at the fed tokens [B, T]).
    With `keep_first` after it, rows keep different numbers of them (speculative decoding)."""
    state, h = _feed(params, cfg, state, tokens)
    return state, _heads(params, cfg, h)


def per_row_ends(state: DecodeState) -> DecodeState:
    """The state with the cache's next slot held per row (int32[B]), as `keep_first` leaves it."""
    end = jnp.broadcast_to(state.cache["end"], state.position.shape)
    return DecodeState(cache={**state.cache, "end": end}, keys=state.keys, position=state.position)


def keep_first(state: DecodeState, fed: int, kept) -> DecodeState:
    """Keeps the first kept int[B] (0 to `fed`) of the `fed` tokens each row was last fed:
    the others leave the cache (their slots are invisible and the row's next tokens are
    written over them) and give back their positions."""
    state = per_row_ends(state)
    start = state.cache["end"] - fed
    slot = jnp.arange(state.keys.shape[1])[None]
    dropped = (slot >= (start + kept)[:, None]) & (slot < state.cache["end"][:, None])
    return DecodeState(
        cache={**state.cache, "end": start + kept},
        keys=state.keys & ~dropped,
        position=state.position - jnp.sum(dropped & state.keys, 1),
    )


def add_free_slots(state: DecodeState, extra: int) -> DecodeState:
    """The state with `extra` more (empty) cache slots after its last."""
    free = lambda a: jnp.pad(a, [(0, 0)] * (a.ndim - 2) + [(0, extra), (0, 0)])
    kv = jax.tree.map(free, {"k": state.cache["k"], "v": state.cache["v"]})
    keys = jnp.pad(state.keys, ((0, 0), (0, extra)))
    return DecodeState(cache={**state.cache, **kv}, keys=keys, position=state.position)


def take_rows(state: DecodeState, rows) -> DecodeState:
    """The decode state of rows int[B'] (beam reordering, repeating a prefill per beam)."""
    return DecodeState(
        cache=nn.take_cache_rows(state.cache, rows),
        keys=state.keys[rows],
        position=state.position[rows],
    )


# ----------------------------------------------------------------------------- sequences


def fixed_body(nodes, edges) -> jax.Array:
    """int[B, N L + (N - 1) E] body n_0 e_0 n_1 ... n_{N-1} in fixed slots, from nodes
    int[B, N, L] and edges int[B, >= N - 1, E] (extra edge slots are dropped)."""
    b, n, _ = nodes.shape
    edges = edges[:, : n - 1]
    pairs = jnp.concatenate([nodes[:, :-1], edges], -1).reshape(b, -1)
    return jnp.concatenate([pairs, nodes[:, -1]], -1)


def fixed_edge_ends(edges, node_len: int) -> jax.Array:
    """int[B, N - 1]: the position of each edge's `</edge>` in `fixed_body` (edges int[B,
    N - 1, E]; a slot past the body's edges points past its end)."""
    slot = jnp.arange(edges.shape[1]) * (node_len + edges.shape[-1])
    return slot + node_len + jnp.argmax(edges == text.END_EDGE, -1)


def compact(tokens, length: int):
    """Visible tokens of each row moved to the front, in order, `<pad>` after.

    tokens int[B, T] -> (int[B, length], where each input slot went int[B, T]; -1 for
    `<pad>` and for tokens that do not fit)."""
    visible = tokens != text.PAD
    where = jnp.cumsum(visible, 1) - 1
    where = jnp.where(visible & (where < length), where, -1)
    rows = jnp.arange(tokens.shape[0])[:, None]
    out = jnp.full((tokens.shape[0], length), text.PAD, tokens.dtype)
    out = out.at[rows, jnp.where(where >= 0, where, length)].set(tokens, mode="drop")
    return out, where
