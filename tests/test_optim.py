"""vinejax.optim against independent numpy implementations and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import nn, optim


def _numpy_adamw(params, grads_seq, lrs, b1, b2, eps, wd, decay, max_norm):
    """Textbook AdamW (Loshchilov & Hutter, Alg. 2) with global-norm clipping, float64."""
    p = {k: v.astype(np.float64) for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(x) for k, x in p.items()}
    for t, (g, lr) in enumerate(zip(grads_seq, lrs), start=1):
        norm = np.sqrt(sum(np.sum(x.astype(np.float64) ** 2) for x in g.values()))
        clip = min(1.0, max_norm / norm)
        for k in p:
            gk = g[k] * clip
            m[k] = b1 * m[k] + (1 - b1) * gk
            v[k] = b2 * v[k] + (1 - b2) * gk**2
            m_hat = m[k] / (1 - b1**t)
            v_hat = v[k] / (1 - b2**t)
            p[k] = p[k] - lr * (m_hat / (np.sqrt(v_hat) + eps) + (wd * p[k] if decay[k] else 0.0))
    return p


def test_adamw_matches_numpy_over_ten_steps():
    rng = np.random.default_rng(0)
    params = {
        "w": rng.standard_normal((4, 3)).astype(np.float32),
        "b": rng.standard_normal(3).astype(np.float32),
    }
    grads_seq = [
        {k: (3 * rng.standard_normal(x.shape)).astype(np.float32) for k, x in params.items()}
        for _ in range(10)
    ]
    cfg = optim.AdamWConfig(b1=0.9, b2=0.99, eps=1e-8, weight_decay=0.05, max_grad_norm=2.0)
    lrs = [float(optim.warmup_cosine(s, 1e-2, 3, 10)) for s in range(1, 11)]

    step = jax.jit(lambda p, g, s, lr: optim.adamw_update(p, g, s, lr, cfg))
    p, state = jax.tree.map(jnp.asarray, params), optim.init_adamw(params)
    for g, lr in zip(grads_seq, lrs):
        p, state, _ = step(p, g, state, lr)
    ref = _numpy_adamw(params, grads_seq, lrs, 0.9, 0.99, 1e-8, 0.05, {"w": True, "b": False}, 2.0)
    assert int(state.count) == 10
    for k in params:
        np.testing.assert_allclose(np.asarray(p[k]), ref[k], rtol=1e-5, atol=1e-6)


def test_a_step_with_a_non_finite_gradient_changes_nothing():
    # NaN in one leaf, inf in another, and finite values whose squares overflow float32:
    # each such step leaves params and state as they were, and the run goes on as if the
    # finite steps were its only ones (the reference skips the others, and their lrs).
    rng = np.random.default_rng(1)
    params = {"w": rng.standard_normal((4, 3)).astype(np.float32), "b": np.ones(3, np.float32)}
    grads_seq = [
        {k: rng.standard_normal(x.shape).astype(np.float32) for k, x in params.items()}
        for _ in range(6)
    ]
    grads_seq[1]["w"][2, 1] = np.nan
    grads_seq[3]["b"][0] = np.inf
    grads_seq[4]["w"][:] = 3e38
    cfg = optim.AdamWConfig(weight_decay=0.05, max_grad_norm=1.0)
    lrs = [1e-2 * (s + 1) for s in range(6)]
    step = jax.jit(lambda p, g, s, lr: optim.adamw_update(p, g, s, lr, cfg))
    p, state = jax.tree.map(jnp.asarray, params), optim.init_adamw(params)
    for i, (g, lr) in enumerate(zip(grads_seq, lrs)):
        before = (p, state)
        p, state, norm = step(p, g, state, lr)
        if i in (1, 3, 4):
            assert not np.isfinite(float(norm))
            for x, y in zip(jax.tree.leaves(before), jax.tree.leaves((p, state))):
                np.testing.assert_array_equal(x, y)
    good = [0, 2, 5]
    assert int(state.count) == len(good)
    ref = _numpy_adamw(
        params,
        [grads_seq[i] for i in good],
        [lrs[i] for i in good],
        cfg.b1,
        cfg.b2,
        cfg.eps,
        cfg.weight_decay,
        {"w": True, "b": False},
        cfg.max_grad_norm,
    )
    for k in params:
        np.testing.assert_allclose(np.asarray(p[k]), ref[k], rtol=1e-5, atol=1e-6)


def test_warmup_cosine_matches_closed_form():
    peak, warm, total, final = 3e-4, 10, 110, 3e-5
    sched = lambda s: float(optim.warmup_cosine(s, peak, warm, total, final))
    assert sched(0) == 0.0
    assert sched(5) == pytest.approx(peak * 5 / 10)
    assert sched(10) == pytest.approx(peak)
    assert sched(60) == pytest.approx(final + 0.5 * (peak - final))  # half-way: cos(pi/2) = 0
    assert sched(35) == pytest.approx(final + 0.5 * (peak - final) * (1 + np.cos(np.pi * 0.25)))
    assert sched(110) == pytest.approx(final) and sched(500) == pytest.approx(final)


def test_ema_matches_closed_form():
    # Constant params p from ema e0: e_n = d^n e0 + (1 - d^n) p.
    e0, p, d, n = jnp.array([1.0, -2.0]), jnp.array([3.0, 5.0]), 0.9, 7
    e = {"x": e0}
    for _ in range(n):
        e = optim.ema_update(e, {"x": p}, d)
    np.testing.assert_allclose(e["x"], d**n * e0 + (1 - d**n) * p, rtol=1e-6)


def test_clip_by_global_norm_caps_the_norm_and_keeps_direction():
    tree = {"a": jnp.array([3.0, 0.0]), "b": jnp.array([[4.0]])}  # norm 5
    clipped, norm = optim.clip_by_global_norm(tree, 1.0)
    assert float(norm) == pytest.approx(5.0)
    assert float(optim.global_norm(clipped)) == pytest.approx(1.0)
    np.testing.assert_allclose(clipped["a"], [0.6, 0.0], rtol=1e-6)
    same, _ = optim.clip_by_global_norm(tree, 10.0)
    np.testing.assert_array_equal(same["b"], tree["b"])


def test_decay_mask_decays_matrices_by_name_whatever_the_rank():
    params = {
        "w": jnp.ones((2, 2)),
        "table": jnp.ones((5, 2)),
        "scale": jnp.ones(2),
        "s": jnp.ones(()),
        # stacked layers: [L, d] norm scales and biases are matrices by rank, not by name
        "layers": {"attn_norm": {"scale": jnp.ones((3, 4))}, "b": jnp.ones((3, 4))},
    }
    mask = optim.default_decay_mask(params)
    assert mask == {
        "w": True,
        "table": True,
        "scale": False,
        "s": False,
        "layers": {"attn_norm": {"scale": False}, "b": False},
    }


def test_mixed_precision_step_keeps_fp32_masters_and_learns():
    """bf16 compute, fp32 master weights and moments: a tiny LM fits a fixed batch."""
    cfg = nn.TransformerConfig(
        vocab_size=11, d_model=16, n_layers=1, n_heads=2, n_kv_heads=2, d_ff=32
    )
    params = jax.jit(nn.init_transformer, static_argnums=1)(jax.random.key(0), cfg)
    tokens = jax.random.randint(jax.random.key(1), (4, 8), 0, 11)
    adam = optim.AdamWConfig(weight_decay=0.0)

    def loss_fn(p):
        hidden, _ = nn.apply_transformer(
            optim.cast_floating(p, jnp.bfloat16), cfg, tokens[:, :-1], dtype=jnp.bfloat16
        )
        logits = nn.lm_logits(p, cfg, hidden)
        assert logits.dtype == jnp.float32
        logp = jax.nn.log_softmax(logits)
        return -jnp.mean(jnp.take_along_axis(logp, tokens[:, 1:, None], -1))

    @jax.jit
    def step(p, s):
        loss, g = jax.value_and_grad(loss_fn)(p)
        p, s, _ = optim.adamw_update(p, g, s, 3e-3, adam)
        return p, s, loss

    state = optim.init_adamw(params)
    first = None
    for _ in range(30):
        params, state, loss = step(params, state)
        first = first if first is not None else float(loss)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.mu))
    assert float(loss) < 0.5 * first
