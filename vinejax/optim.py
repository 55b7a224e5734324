"""AdamW, learning-rate schedules, global-norm clipping and parameter EMA.

Pure functions over pytrees of arrays. Moments and master weights stay float32
whatever dtype the forward pass computes in (`cast_floating` gives bf16 compute
copies), so mixed precision is: loss(cast_floating(params, bf16)) -> fp32 grads
-> `adamw_update` on fp32 masters.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class AdamWConfig:
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 0.1
    max_grad_norm: float | None = 1.0  # None disables clipping


class AdamWState(NamedTuple):
    count: jax.Array  # int32[]: completed steps
    mu: dict  # first moments, like params
    nu: dict  # second moments, like params


def init_adamw(params) -> AdamWState:
    zeros = lambda p: jnp.zeros_like(p, jnp.float32)
    return AdamWState(
        jnp.zeros((), jnp.int32), jax.tree.map(zeros, params), jax.tree.map(zeros, params)
    )


DECAYED = ("w", "table", "lora_a", "lora_b")  # dense kernels, embeddings, adapters


def default_decay_mask(params):
    """Decay weight matrices by name (dense `w`, embedding `table`, LoRA factors), never
    biases, norm scales or scalars, whatever their rank: stacked layers give norm
    scales a leading [L] axis, so rank alone would decay them."""

    def mask(path, leaf):
        name = getattr(path[-1], "key", None) if path else None
        return name in DECAYED

    return jax.tree_util.tree_map_with_path(mask, params)


def global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree.leaves(tree)))


def clip_by_global_norm(tree, max_norm: float):
    """Scales the whole tree so its global norm is at most max_norm. Returns (tree, norm)."""
    norm = global_norm(tree)
    scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
    return jax.tree.map(lambda x: (x * scale).astype(x.dtype), tree), norm


def adamw_update(params, grads, state: AdamWState, lr, cfg: AdamWConfig, decay_mask=None):
    """One AdamW step with decoupled weight decay (Loshchilov & Hutter, 2019).

    p <- p - lr * (m_hat / (sqrt(v_hat) + eps) + wd * mask * p)
    Returns (new_params, new_state, grad_norm before clipping).

    A step whose gradient norm is not finite (a NaN or inf gradient, or one whose squares
    overflow float32) changes nothing: params and state come back as they were, the count
    not advanced, so one bad batch poisons neither the weights nor the moments. Callers
    see it in the returned norm, and as steps taken minus `state.count`.
    """
    if cfg.max_grad_norm is not None:
        grads, gnorm = clip_by_global_norm(grads, cfg.max_grad_norm)
    else:
        gnorm = global_norm(grads)
    if decay_mask is None:
        decay_mask = default_decay_mask(params)
    count = state.count + 1
    t = count.astype(jnp.float32)
    mu = jax.tree.map(
        lambda m, g: cfg.b1 * m + (1 - cfg.b1) * g.astype(jnp.float32), state.mu, grads
    )
    nu = jax.tree.map(
        lambda v, g: cfg.b2 * v + (1 - cfg.b2) * jnp.square(g.astype(jnp.float32)), state.nu, grads
    )
    c1, c2 = 1 - cfg.b1**t, 1 - cfg.b2**t

    def step(p, m, v, decay):
        update = (m / c1) / (jnp.sqrt(v / c2) + cfg.eps)
        update = update + jnp.where(decay, cfg.weight_decay, 0.0) * p.astype(jnp.float32)
        return (p.astype(jnp.float32) - lr * update).astype(p.dtype)

    new_params = jax.tree.map(step, params, mu, nu, decay_mask)
    finite = jnp.isfinite(gnorm)
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
    new_state = AdamWState(jnp.where(finite, count, state.count), mu, nu)
    return keep(new_params, params), keep(new_state, state), gnorm


def warmup_cosine(step, peak_lr: float, warmup_steps: int, total_steps: int, final_lr: float = 0.0):
    """Linear warmup from 0 to peak over warmup_steps, then cosine decay to final_lr at total_steps."""
    step = jnp.asarray(step, jnp.float32)
    warm = peak_lr * step / max(warmup_steps, 1)
    progress = jnp.clip((step - warmup_steps) / max(total_steps - warmup_steps, 1), 0.0, 1.0)
    cosine = final_lr + 0.5 * (peak_lr - final_lr) * (1 + jnp.cos(jnp.pi * progress))
    return jnp.where(step < warmup_steps, warm, cosine)


def ema_update(ema, params, decay: float):
    """ema <- decay * ema + (1 - decay) * params (the EMA target network of the value head)."""
    return jax.tree.map(lambda e, p: decay * e + (1 - decay) * p.astype(e.dtype), ema, params)


def cast_floating(tree, dtype):
    """Casts floating-point leaves to dtype (e.g. bf16 compute copies of fp32 masters)."""
    return jax.tree.map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
    )
