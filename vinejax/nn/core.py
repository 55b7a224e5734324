"""Dense layers, embeddings and normalisation as pure functions over dict pytrees.

Parameters are float32 master weights; `apply_*` computes in the dtype of its
input activations (weights are cast at use), so bf16 compute with fp32 masters is
`apply_*(params, x.astype(jnp.bfloat16))`. Normalisation statistics are always
computed in float32.

A dense parameter dict may carry a low-rank adapter (`lora_a`, `lora_b`,
`lora_scale`, see `vinejax.nn.lora`); `apply_dense` adds its contribution, so any
model built from `apply_dense` can be adapted without changes.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

Params = dict


def stat_dtype(dtype):
    """Dtype for statistics and accumulation: at least float32 (float64 stays float64)."""
    return jnp.promote_types(dtype, jnp.float32)


@dataclasses.dataclass(frozen=True)
class DenseConfig:
    d_in: int
    d_out: int
    use_bias: bool = True
    # Weights ~ N(0, (init_scale / sqrt(d_in))^2): unit-variance outputs for unit inputs.
    init_scale: float = 1.0


def init_dense(key: jax.Array, cfg: DenseConfig) -> Params:
    std = cfg.init_scale / jnp.sqrt(cfg.d_in)
    params = {"w": std * jax.random.normal(key, (cfg.d_in, cfg.d_out), jnp.float32)}
    if cfg.use_bias:
        params["b"] = jnp.zeros((cfg.d_out,), jnp.float32)
    return params


def apply_dense(params: Params, x: jax.Array, out_dtype=None) -> jax.Array:
    """x: [..., d_in] -> [..., d_out], computed in x.dtype, accumulated in `out_dtype`."""
    dt, out_dtype = x.dtype, out_dtype or x.dtype
    y = jnp.matmul(x, params["w"].astype(dt), preferred_element_type=out_dtype)
    if "lora_a" in params:
        low = (x @ params["lora_a"].astype(dt)) @ params["lora_b"].astype(dt)
        y = y + (params["lora_scale"] * low).astype(out_dtype)
    if "b" in params:
        y = y + params["b"].astype(out_dtype)
    return y


@dataclasses.dataclass(frozen=True)
class EmbedConfig:
    vocab_size: int
    dim: int
    init_std: float = 0.02


def init_embed(key: jax.Array, cfg: EmbedConfig) -> Params:
    return {"table": cfg.init_std * jax.random.normal(key, (cfg.vocab_size, cfg.dim), jnp.float32)}


# Vocabularies up to this size take the table's gradient as a one-hot matmul instead of
# the gather's scatter-add: on a GPU the scatter-add of repeated ids is atomic, in no fixed
# order, so two runs of one training differed in 64 of 74 leaves after 40 steps (an H200,
# jaxlib 0.11.2; --xla_gpu_deterministic_ops, XLA's remedy, made the loss itself 0.08% off)
DETERMINISTIC_GRAD_VOCAB = 4096


def apply_embed(params: Params, ids: jax.Array, dtype=jnp.float32) -> jax.Array:
    """ids: [...] int -> [..., dim] in `dtype`. Reverse-mode only up to
    DETERMINISTIC_GRAD_VOCAB (a custom VJP: jax.jvp through it raises)."""
    table = params["table"]
    if table.shape[0] <= DETERMINISTIC_GRAD_VOCAB:
        return _take_rows(table, ids).astype(dtype)
    return jnp.take(table, ids, axis=0).astype(dtype)


@jax.custom_vjp
def _take_rows(table: jax.Array, ids: jax.Array) -> jax.Array:
    return jnp.take(table, ids, axis=0)


def _take_rows_fwd(table, ids):
    return _take_rows(table, ids), (ids, table.shape[0])


def _take_rows_bwd(saved, g):
    ids, vocab = saved
    flat = ids.reshape(-1)
    flat = jnp.where(flat < 0, flat + vocab, flat)  # as take reads a negative id
    one_hot = (flat[:, None] == jnp.arange(vocab)[None, :]).astype(g.dtype)  # [N, V]
    grad = jnp.matmul(one_hot.T, g.reshape(flat.shape[0], -1), precision="highest")
    return grad, None


_take_rows.defvjp(_take_rows_fwd, _take_rows_bwd)


def embed_logits(params: Params, x: jax.Array) -> jax.Array:
    """Tied output projection x @ table.T, accumulated in float32. x: [..., dim] -> [..., vocab]."""
    return jnp.einsum(
        "...d,vd->...v",
        x,
        params["table"].astype(x.dtype),
        preferred_element_type=stat_dtype(x.dtype),
    )


@dataclasses.dataclass(frozen=True)
class NormConfig:
    dim: int
    kind: str = "rms"  # "rms" | "layer"
    eps: float = 1e-6

    def __post_init__(self):
        if self.kind not in ("rms", "layer"):
            raise ValueError(f"unknown norm kind {self.kind!r}; known: 'rms', 'layer'")


def init_norm(key: jax.Array, cfg: NormConfig) -> Params:
    del key  # deterministic initialisation; the key keeps the init_* signature uniform
    params = {"scale": jnp.ones((cfg.dim,), jnp.float32)}
    if cfg.kind == "layer":
        params["bias"] = jnp.zeros((cfg.dim,), jnp.float32)
    return params


def apply_norm(params: Params, cfg: NormConfig, x: jax.Array) -> jax.Array:
    """RMSNorm or LayerNorm over the last axis; statistics in >= float32, output in x.dtype."""
    x32 = x.astype(stat_dtype(x.dtype))
    if cfg.kind == "layer":
        x32 = x32 - jnp.mean(x32, axis=-1, keepdims=True)
    y = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + cfg.eps)
    y = y * params["scale"]
    if cfg.kind == "layer":
        y = y + params["bias"]
    return y.astype(x.dtype)
