"""Pre-norm transformer blocks (attention + SwiGLU MLP) and a scanned stack.

Layer parameters are stacked on a leading [L] axis and the stack runs under
`lax.scan`, so compile time does not grow with depth. A KV cache for the whole
stack is {"k": [L, B, Hkv, S, Dh], "v": ..., "end": int32[]}, or with
`TransformerConfig.unroll_cached` a tuple of L [B, Hkv, S, Dh] buffers for k and v
(cached calls then loop over the layers in Python; `init_stack_cache`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vinejax.nn import attention as attn
from vinejax.nn.core import (
    DenseConfig,
    EmbedConfig,
    NormConfig,
    Params,
    apply_dense,
    apply_embed,
    apply_norm,
    embed_logits,
    init_dense,
    init_embed,
    init_norm,
    stat_dtype,
)


@dataclasses.dataclass(frozen=True)
class TransformerConfig:
    vocab_size: int
    d_model: int
    n_layers: int
    n_heads: int
    n_kv_heads: int
    d_ff: int
    norm: str = "rms"
    rope_base: float = 10_000.0
    tie_embeddings: bool = False
    attention_impl: str | None = "xla"
    remat: bool = False  # recompute block activations in the backward pass
    # cached calls (prefill, decoding) run the layers as a Python loop over one cache
    # buffer per layer (`init_stack_cache`), not a scan over a stacked cache: a scan
    # iteration is a loop-condition round trip to the host on a GPU, and a layer's slice
    # of a stacked cache is copied out for its attention at every call; longer compiles
    unroll_cached: bool = False

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    @property
    def attention(self) -> attn.AttentionConfig:
        return attn.AttentionConfig(
            self.d_model,
            self.n_heads,
            self.n_kv_heads,
            self.head_dim,
            self.rope_base,
            self.attention_impl,
        )

    @property
    def norm_cfg(self) -> NormConfig:
        return NormConfig(self.d_model, self.norm)


# ----------------------------------------------------------------------------- block


def init_block(key: jax.Array, cfg: TransformerConfig) -> Params:
    ka, kg, ku, kd, kn1, kn2 = jax.random.split(key, 6)
    # Residual-branch outputs scaled by 1/sqrt(2 L) keep the stream's variance flat in depth.
    out_scale = 1.0 / jnp.sqrt(2.0 * cfg.n_layers)
    params_attn = attn.init_attention(ka, cfg.attention)
    params_attn["o"]["w"] = params_attn["o"]["w"] * out_scale
    return {
        "attn_norm": init_norm(kn1, cfg.norm_cfg),
        "attn": params_attn,
        "mlp_norm": init_norm(kn2, cfg.norm_cfg),
        "mlp": {
            "gate": init_dense(kg, DenseConfig(cfg.d_model, cfg.d_ff, use_bias=False)),
            "up": init_dense(ku, DenseConfig(cfg.d_model, cfg.d_ff, use_bias=False)),
            "down": init_dense(
                kd, DenseConfig(cfg.d_ff, cfg.d_model, use_bias=False, init_scale=out_scale)
            ),
        },
    }


def apply_block(
    params: Params,
    cfg: TransformerConfig,
    x: jax.Array,
    positions: jax.Array,
    mask: jax.Array | None,
    cache: dict | None = None,
    is_causal: bool = False,
) -> tuple[jax.Array, dict | None]:
    """x: [B, T, D] -> ([B, T, D], cache). See `attention.apply_attention` for masks."""
    h = apply_norm(params["attn_norm"], cfg.norm_cfg, x)
    h, cache = attn.apply_attention(
        params["attn"], cfg.attention, h, positions, mask, cache, is_causal
    )
    x = x + h
    h = apply_norm(params["mlp_norm"], cfg.norm_cfg, x)
    mlp = params["mlp"]
    h = jax.nn.silu(apply_dense(mlp["gate"], h)) * apply_dense(mlp["up"], h)
    return x + apply_dense(mlp["down"], h), cache


# ----------------------------------------------------------------------------- stack


def init_stack(key: jax.Array, cfg: TransformerConfig) -> Params:
    """Layer params stacked on a leading [n_layers] axis."""
    return jax.vmap(lambda k: init_block(k, cfg))(jax.random.split(key, cfg.n_layers))


def apply_stack(
    params: Params,
    cfg: TransformerConfig,
    x: jax.Array,
    positions: jax.Array,
    mask: jax.Array | None,
    cache: dict | None = None,
    is_causal: bool = False,
) -> tuple[jax.Array, dict | None]:
    """Runs the stacked blocks (lax.scan, or a Python loop over a per-layer cache with
    cfg.unroll_cached). x: [B, T, D]."""

    if cache is None:
        block = lambda x, layer_params: (
            apply_block(layer_params, cfg, x, positions, mask, None, is_causal)[0],
            None,
        )
        x, _ = jax.lax.scan(jax.checkpoint(block) if cfg.remat else block, x, params)
        return x, None

    if isinstance(cache["k"], tuple):  # one buffer per layer: read and written in place
        ks, vs = [], []
        for i, (k, v) in enumerate(zip(cache["k"], cache["v"], strict=True)):
            layer_params = jax.tree.map(lambda a, i=i: a[i], params)
            kv = {"k": k, "v": v, "end": cache["end"]}
            x, kv = apply_block(layer_params, cfg, x, positions, mask, kv, is_causal)
            ks.append(kv["k"])
            vs.append(kv["v"])
        return x, {"k": tuple(ks), "v": tuple(vs), "end": cache["end"] + x.shape[1]}

    # The whole stack's cache is the scan's carry, and each layer writes only its new
    # slots of it (attention._write_cache): as scanned inputs and outputs it would be
    # copied whole at every call, at every decoding step.
    def layer(carry, layer_params):
        x, kv, i = carry
        y, kv = apply_block(
            layer_params,
            cfg,
            x,
            positions,
            mask,
            {**kv, "end": cache["end"], "layer": i},
            is_causal,
        )
        return (y, {"k": kv["k"], "v": kv["v"]}, i + 1), None

    kv = {"k": cache["k"], "v": cache["v"]}
    (x, kv, _), _ = jax.lax.scan(layer, (x, kv, jnp.int32(0)), params)
    return x, {**kv, "end": cache["end"] + x.shape[1]}


def init_stack_cache(cfg: TransformerConfig, batch: int, num_slots: int, dtype=jnp.float32):
    """The stack's KV cache: k and v stacked [L, B, Hkv, S, Dh] for the layer scan, or with
    cfg.unroll_cached a tuple of L buffers [B, Hkv, S, Dh] (see TransformerConfig)."""
    one = attn.init_kv_cache(cfg.attention, batch, num_slots, dtype)
    if cfg.unroll_cached:
        layers = lambda a: (a,) * cfg.n_layers
    else:
        layers = lambda a: jnp.broadcast_to(a, (cfg.n_layers,) + a.shape)
    return {"k": layers(one["k"]), "v": layers(one["v"]), "end": one["end"]}


def take_cache_rows(cache: dict, rows) -> dict:
    """Rows int[B'] of a stack's KV cache (beam reordering), in either layout."""
    if isinstance(cache["k"], tuple):
        pick = lambda a: a[rows]
    else:
        pick = lambda a: a[:, rows]
    end = cache["end"][rows] if cache["end"].ndim else cache["end"]
    return {**jax.tree.map(pick, {"k": cache["k"], "v": cache["v"]}), "end": end}


# ----------------------------------------------------------------------------- language model


def init_transformer(key: jax.Array, cfg: TransformerConfig) -> Params:
    ke, kl, kn, kh = jax.random.split(key, 4)
    params = {
        "embed": init_embed(ke, EmbedConfig(cfg.vocab_size, cfg.d_model)),
        "layers": init_stack(kl, cfg),
        "final_norm": init_norm(kn, cfg.norm_cfg),
    }
    if not cfg.tie_embeddings:
        params["head"] = init_dense(
            kh, DenseConfig(cfg.d_model, cfg.vocab_size, use_bias=False, init_scale=0.5)
        )
    return params


def apply_transformer(
    params: Params,
    cfg: TransformerConfig,
    tokens: jax.Array,
    positions: jax.Array | None = None,
    mask: jax.Array | None = None,
    cache: dict | None = None,
    dtype=jnp.float32,
    is_causal: bool = False,
) -> tuple[jax.Array, dict | None]:
    """tokens: [B, T] int -> (final hidden states [B, T, D] in `dtype`, cache).

    Without positions, tokens sit at 0..T-1 (with a cache: at the slots they are written
    to, `cache["end"]` on, a row's own with end int32[B]). Without a mask: causal (with a
    cache: over slots, so that positions which skip padding still see the right slots).
    is_causal is for cacheless calls: a fused causal kernel aligns its mask top-left, which
    is wrong for a query at slot end > 0.
    """
    b, t = tokens.shape
    if cache is not None and is_causal:
        raise ValueError("is_causal=True with a cache: pass a mask (or none) instead")
    slots = jnp.arange(t) if cache is None else cache["end"][..., None] + jnp.arange(t)
    slots = jnp.broadcast_to(slots, (b, t))
    if positions is None:
        positions = slots
    if mask is None and not is_causal:
        if cache is None:
            is_causal = True
        else:
            mask = attn.cache_causal_mask(slots, attn.cache_slots(cache))
    x = apply_embed(params["embed"], tokens, dtype)
    x, cache = apply_stack(params["layers"], cfg, x, positions, mask, cache, is_causal)
    return apply_norm(params["final_norm"], cfg.norm_cfg, x), cache


def lm_logits(params: Params, cfg: TransformerConfig, hidden: jax.Array) -> jax.Array:
    """hidden: [..., D] -> logits [..., vocab], accumulated in >= float32."""
    if cfg.tie_embeddings:
        return embed_logits(params["embed"], hidden)
    return apply_dense(params["head"], hidden, out_dtype=stat_dtype(hidden.dtype))
