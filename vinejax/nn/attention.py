"""Multi-head attention with grouped KV heads, rotary positions, masks and a KV cache.

Masks are boolean, True where a query may attend to a key, shaped [..., T, S]
(queries x keys) and broadcast over heads. The prefix-LM layout of DESIGN.md
(instruction and s0 bidirectional, the rest causal) is `prefix_lm_mask`; the
System 1 layout (prefix, a done token that reads only the prefix, an action
chunk that reads the prefix and itself) is `block_mask` with a visibility table.

A KV cache is a dict {"k": [B, Hkv, S, Dh], "v": [B, Hkv, S, Dh], "end": int32[]}
holding S slots of which the first `end` are written (head-major: see `init_kv_cache`).
With a cache, `x` holds the T new tokens, which are written at slots [end, end + T),
and the mask has S key columns (use `cache_causal_mask` for plain incremental decoding).
`end` may also be int32[B], each row's own next slot (rows that keep different numbers
of tokens, as in speculative decoding).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vinejax.nn.core import DenseConfig, Params, apply_dense, init_dense, stat_dtype


@dataclasses.dataclass(frozen=True)
class AttentionConfig:
    d_model: int
    n_heads: int
    n_kv_heads: int
    head_dim: int
    rope_base: float = 10_000.0
    # "xla": our einsum softmax (any dtype, float64-exact); "cudnn" (GPU flash attention)
    # or None: jax.nn.dot_product_attention's fused kernels.
    implementation: str | None = "xla"

    def __post_init__(self):
        if self.n_heads % self.n_kv_heads:
            raise ValueError(
                f"n_heads={self.n_heads} must be a multiple of n_kv_heads={self.n_kv_heads}"
            )
        if self.head_dim % 2:
            raise ValueError(f"head_dim={self.head_dim} must be even for rotary positions")


def init_attention(key: jax.Array, cfg: AttentionConfig) -> Params:
    kq, kk, kv, ko = jax.random.split(key, 4)
    dq, dkv = cfg.n_heads * cfg.head_dim, cfg.n_kv_heads * cfg.head_dim
    return {
        "q": init_dense(kq, DenseConfig(cfg.d_model, dq, use_bias=False)),
        "k": init_dense(kk, DenseConfig(cfg.d_model, dkv, use_bias=False)),
        "v": init_dense(kv, DenseConfig(cfg.d_model, dkv, use_bias=False)),
        "o": init_dense(ko, DenseConfig(dq, cfg.d_model, use_bias=False)),
    }


# ----------------------------------------------------------------------------- positions


def apply_rope(x: jax.Array, positions: jax.Array, base: float) -> jax.Array:
    """Rotary embedding (half-split convention). x: [B, T, H, Dh], positions: [B, T]."""
    half = x.shape[-1] // 2
    dt = stat_dtype(x.dtype)
    freq = base ** (-jnp.arange(half, dtype=dt) / half)
    angle = positions.astype(dt)[..., None, None] * freq  # [B, T, 1, half]
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    x1, x2 = jnp.split(x.astype(dt), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


# ----------------------------------------------------------------------------- masks


def causal_mask(length: int) -> jax.Array:
    """[T, T]: query q sees keys k <= q."""
    return jnp.tril(jnp.ones((length, length), bool))


def prefix_lm_mask(prefix_len: jax.Array | int, length: int) -> jax.Array:
    """[..., T, T]: keys of the prefix are visible to all; the rest is causal.

    Prefix positions see only the prefix (never a later causal position).
    `prefix_len` may be batched ([B] -> [B, T, T]).
    """
    q = jnp.arange(length)[:, None]
    k = jnp.arange(length)[None, :]
    prefix_len = jnp.asarray(prefix_len)[..., None, None]
    return (k <= q) | (k < prefix_len)


def block_mask(block_ids: jax.Array, visible: jax.Array) -> jax.Array:
    """[..., T, T] from per-token block ids [..., T] and a block visibility table.

    visible[i, j] says whether a token of block i attends to tokens of block j
    (all of them: blocks are bidirectional inside). A lower-triangular table gives
    the block-causal mask of pi0-style action experts.
    """
    visible = jnp.asarray(visible, bool)
    return visible[block_ids[..., :, None], block_ids[..., None, :]]


def cache_causal_mask(positions: jax.Array, num_slots: int) -> jax.Array:
    """[B, T, S]: a query at absolute position p sees cache slots s <= p."""
    return jnp.arange(num_slots)[None, None, :] <= positions[..., :, None]


# ----------------------------------------------------------------------------- cache


def init_kv_cache(cfg: AttentionConfig, batch: int, num_slots: int, dtype=jnp.float32) -> dict:
    """Keys and values head-major, [B, Hkv, S, Dh]: the layout attention contracts in, so a
    decoding step reads the cache where it lies rather than transposing all of it."""
    shape = (batch, cfg.n_kv_heads, num_slots, cfg.head_dim)
    return {
        "k": jnp.zeros(shape, dtype),
        "v": jnp.zeros(shape, dtype),
        "end": jnp.zeros((), jnp.int32),
    }


def cache_slots(cache: dict) -> int:
    """S of a cache from init_kv_cache (or of a stack's, `transformer.init_stack_cache`)."""
    return jax.tree.leaves(cache["k"])[0].shape[-2]


def _write_cache(cache: dict, k: jax.Array, v: jax.Array) -> tuple[dict, jax.Array, jax.Array]:
    """k, v: [B, Hkv, T, Dh] written at slots end..end+T (a row's own with end int32[B]).
    Returns (cache, the layer's keys, values [B, Hkv, S, Dh]).

    With cache["layer"], cache["k"] and cache["v"] are a whole stack's [L, B, Hkv, S, Dh]
    (`transformer.apply_stack`) and only this layer's new slots are written, in place:
    a decoding step then copies no cache, it only reads its own layer's."""
    layer, end = cache.get("layer"), cache["end"]
    lead = () if layer is None else (layer,)
    new = {}
    for name, x in (("k", k), ("v", v)):
        x = x.astype(cache[name].dtype).reshape((1,) * len(lead) + x.shape)
        if end.ndim:  # a row's own slots: vmap over the rows, axis len(lead) of the cache
            write = lambda c, u, e: jax.lax.dynamic_update_slice(c, u, (*lead, 0, e, 0))
            rows = len(lead)
            new[name] = jax.vmap(write, (rows, rows, 0), rows)(cache[name], x, end)
        else:
            new[name] = jax.lax.dynamic_update_slice(cache[name], x, (*lead, 0, 0, end, 0))
    own = lambda a: a if layer is None else jax.lax.dynamic_index_in_dim(a, layer, 0, False)
    return {**cache, **new, "end": end + k.shape[2]}, own(new["k"]), own(new["v"])


# ----------------------------------------------------------------------------- attention


def apply_attention(
    params: Params,
    cfg: AttentionConfig,
    x: jax.Array,
    positions: jax.Array,
    mask: jax.Array | None,
    cache: dict | None = None,
    is_causal: bool = False,
) -> tuple[jax.Array, dict | None]:
    """Self-attention of x: [B, T, D] at absolute `positions`: [B, T].

    mask: [B or 1, T, S] bool (S = T without a cache, the slot count with one), or
    None with is_causal=True for a plain causal mask (lets cuDNN use its fused
    causal kernel). Returns (y: [B, T, D], updated cache or None).
    """
    b, t, _ = x.shape
    q = apply_dense(params["q"], x).reshape(b, t, cfg.n_heads, cfg.head_dim)
    k = apply_dense(params["k"], x).reshape(b, t, cfg.n_kv_heads, cfg.head_dim)
    v = apply_dense(params["v"], x).reshape(b, t, cfg.n_kv_heads, cfg.head_dim)
    q = apply_rope(q, positions, cfg.rope_base)
    k = apply_rope(k, positions, cfg.rope_base).swapaxes(1, 2)  # [B, Hkv, T, Dh]
    v = v.swapaxes(1, 2)
    if cache is not None:
        cache, k, v = _write_cache(cache, k, v)
        k, v = k.astype(x.dtype), v.astype(x.dtype)
    if cfg.implementation == "xla":
        if mask is None and is_causal:
            mask = causal_mask(t)
        y = _attend(q, k, v, mask)
    else:
        if mask is not None:
            mask = jnp.broadcast_to(mask, (b,) + mask.shape[-2:])[:, None]  # [B, 1, T, S]
        y = jax.nn.dot_product_attention(
            q,
            k.swapaxes(1, 2),  # [B, S, Hkv, Dh]
            v.swapaxes(1, 2),
            mask=mask,
            is_causal=is_causal and mask is None,
            implementation=cfg.implementation,
        )
    return apply_dense(params["o"], y.reshape(b, t, cfg.n_heads * cfg.head_dim)), cache


def _attend(q, k, v, mask):
    """Softmax attention with grouped KV heads. q: [B, T, H, Dh], k/v: [B, Hkv, S, Dh].

    Logits and softmax in >= float32 (exact in float64, unlike the fused kernels).
    """
    b, t, h, d = q.shape
    hkv = k.shape[1]
    q = q.reshape(b, t, hkv, h // hkv, d)
    dt = stat_dtype(q.dtype)
    logits = jnp.einsum("btkgd,bksd->bkgts", q, k, preferred_element_type=dt) / jnp.sqrt(d)
    if mask is not None:
        mask = jnp.broadcast_to(mask, (b,) + mask.shape[-2:])[:, None, None]  # [B, 1, 1, T, S]
        logits = jnp.where(mask, logits, jnp.finfo(dt).min)
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    y = jnp.einsum("bkgts,bksd->btkgd", weights, v)
    return y.reshape(b, t, h, d)
