"""vinejax.nn: gradients against float64 finite differences, masks, KV cache, LoRA."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fd import assert_grads_match_fd, to_f64
from hypothesis import given, settings
from hypothesis import strategies as st

from vinejax import nn

TINY = nn.TransformerConfig(vocab_size=23, d_model=16, n_layers=2, n_heads=4, n_kv_heads=2, d_ff=24)


@pytest.fixture(scope="module")
def base():
    """The tiny model's params, initialised once (jitted: eager init is slow on CPU)."""
    return jax.jit(nn.init_transformer, static_argnums=1)(jax.random.key(0), TINY)


def _cotangent(shape, seed=1):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape))


# ----------------------------------------------------------------------------- gradients


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def test_dense_grad_matches_finite_differences(x64):
    params = to_f64(nn.init_dense(jax.random.key(0), nn.DenseConfig(5, 3)))
    x = _cotangent((4, 5), seed=2)
    ct = _cotangent((4, 3))
    assert_grads_match_fd(lambda a: jnp.sum(nn.apply_dense(a[0], a[1]) * ct), (params, x))


def test_embedding_grad_matches_finite_differences(x64):
    params = to_f64(nn.init_embed(jax.random.key(0), nn.EmbedConfig(7, 4)))
    ids = jnp.array([[0, 3, 3, 6]])
    ct = _cotangent((1, 4, 4))
    f = lambda p: (
        jnp.sum(nn.apply_embed(p, ids, jnp.float64) * ct) + jnp.sum(nn.embed_logits(p, ct[0]) ** 2)
    )
    assert_grads_match_fd(f, params)


@pytest.mark.parametrize("vocab", [7, nn.core.DETERMINISTIC_GRAD_VOCAB + 1])
def test_embedding_grad_adds_each_ids_cotangents_into_its_row(vocab):
    """The one-hot matmul (small vocabularies) and the gather's scatter-add (large ones)
    give the table gradient numpy's add.at gives, repeated ids summed."""
    table = nn.init_embed(jax.random.key(0), nn.EmbedConfig(vocab, 4))
    ids = jnp.array([[0, 3, 3, 6], [6, 6, 1, -1]])  # -1: the last row, as take reads it
    ct = np.asarray(_cotangent((2, 4, 4)), np.float32)
    grad = jax.grad(lambda p: jnp.sum(nn.apply_embed(p, ids) * ct))(table)["table"]
    want = np.zeros((vocab, 4), np.float32)
    np.add.at(want, np.asarray(ids).reshape(-1) % vocab, ct.reshape(-1, 4))
    np.testing.assert_allclose(grad, want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("kind", ["rms", "layer"])
def test_norm_grad_matches_finite_differences(x64, kind):
    cfg = nn.NormConfig(6, kind)
    params = to_f64(nn.init_norm(jax.random.key(0), cfg))
    params = jax.tree.map(lambda p: p + 0.1 * _cotangent(p.shape, 3), params)
    x = _cotangent((3, 6), seed=4)
    ct = _cotangent((3, 6))
    assert_grads_match_fd(lambda a: jnp.sum(nn.apply_norm(a[0], cfg, a[1]) * ct), (params, x))


def test_attention_grad_matches_finite_differences(x64):
    cfg = TINY.attention
    params = to_f64(nn.init_attention(jax.random.key(0), cfg))
    x = _cotangent((2, 5, cfg.d_model), seed=5)
    pos = jnp.broadcast_to(jnp.arange(5), (2, 5))
    mask = nn.prefix_lm_mask(jnp.array([2, 0]), 5)
    ct = _cotangent((2, 5, cfg.d_model))
    f = lambda a: jnp.sum(nn.apply_attention(a[0], cfg, a[1], pos, mask)[0] * ct)
    assert_grads_match_fd(f, (params, x))


def test_block_and_stack_grad_match_finite_differences(x64):
    params = to_f64(nn.init_stack(jax.random.key(0), TINY))
    x = _cotangent((2, 4, TINY.d_model), seed=6)
    pos = jnp.broadcast_to(jnp.arange(4), (2, 4))
    mask = nn.causal_mask(4)
    ct = _cotangent((2, 4, TINY.d_model))
    f = lambda a: jnp.sum(nn.apply_stack(a[0], TINY, a[1], pos, mask)[0] * ct)
    assert_grads_match_fd(f, (params, x))
    one = jax.tree.map(lambda p: p[0], params)
    g = lambda a: jnp.sum(nn.apply_block(a[0], TINY, a[1], pos, mask)[0] * ct)
    assert_grads_match_fd(g, (one, x))


def test_transformer_and_lora_grad_match_finite_differences(x64, base):
    params = to_f64(nn.add_lora(jax.random.key(1), base, nn.LoraConfig(rank=2, zero_init_b=False)))
    tokens = jnp.array([[1, 5, 2, 9], [0, 0, 4, 22]])
    ct = _cotangent((2, 4, TINY.vocab_size))

    def f(p):
        hidden, _ = nn.apply_transformer(p, TINY, tokens, dtype=jnp.float64)
        return jnp.sum(nn.lm_logits(p, TINY, hidden) * ct)

    assert_grads_match_fd(f, params)


# ----------------------------------------------------------------------------- attention semantics


def _numpy_attention(q, k, v, mask):
    """Naive float64 reference: q [T, H, D], k/v [S, Hkv, D], mask [T, S]."""
    t, h, d = q.shape
    group = h // k.shape[1]
    out = np.zeros_like(q)
    for head in range(h):
        kh, vh = k[:, head // group], v[:, head // group]
        logits = q[:, head] @ kh.T / np.sqrt(d)
        logits = np.where(mask, logits, -np.inf)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        w /= w.sum(-1, keepdims=True)
        out[:, head] = w @ vh
    return out


def test_attention_matches_numpy_reference_with_grouped_heads():
    cfg = TINY.attention
    params = nn.init_attention(jax.random.key(3), cfg)
    x = jax.random.normal(jax.random.key(4), (1, 6, cfg.d_model))
    pos = jnp.arange(6)[None]
    mask = nn.prefix_lm_mask(3, 6)
    y, _ = nn.apply_attention(params, cfg, x, pos, mask)

    proj = lambda name, heads: np.asarray(x[0] @ params[name]["w"]).reshape(6, heads, cfg.head_dim)
    q = np.asarray(nn.attention.apply_rope(jnp.asarray(proj("q", 4))[None], pos, cfg.rope_base))[0]
    k = np.asarray(nn.attention.apply_rope(jnp.asarray(proj("k", 2))[None], pos, cfg.rope_base))[0]
    v = proj("v", 2)
    ref = _numpy_attention(q.astype(np.float64), k, v, np.asarray(mask)).reshape(6, -1)
    ref = ref @ np.asarray(params["o"]["w"])
    np.testing.assert_allclose(np.asarray(y[0]), ref, rtol=1e-4, atol=1e-5)


def test_rope_preserves_norm_and_makes_scores_relative():
    x = jax.random.normal(jax.random.key(0), (1, 1, 1, 8))
    y = jax.random.normal(jax.random.key(1), (1, 1, 1, 8))
    rot = lambda a, p: nn.attention.apply_rope(a, jnp.array([[p]]), 10_000.0)
    np.testing.assert_allclose(jnp.linalg.norm(rot(x, 7)), jnp.linalg.norm(x), rtol=1e-6)
    score = lambda p, q: jnp.sum(rot(x, p) * rot(y, q))
    np.testing.assert_allclose(score(3, 1), score(12, 10), rtol=1e-5)


@settings(max_examples=60, deadline=None)
@given(length=st.integers(1, 24), data=st.data())
def test_prefix_lm_mask_never_sees_a_later_causal_position(length, data):
    prefix = data.draw(st.integers(0, length))
    mask = np.asarray(nn.prefix_lm_mask(prefix, length))
    q, k = np.nonzero(mask)
    # Any visible key at or past the prefix must not be later than its query.
    assert np.all((k < prefix) | (k <= q))
    # The prefix is fully bidirectional and every token sees itself.
    assert mask[:prefix, :prefix].all() and np.diag(mask).all()
    # Prefix queries never see any causal token.
    assert not mask[:prefix, prefix:].any()


@settings(max_examples=8, deadline=None)
@given(prefix=st.integers(0, 6), changed=st.integers(0, 6))
def test_model_outputs_before_a_causal_token_ignore_it(prefix, changed, tiny_forward):
    """Behavioural check of the mask through the whole model."""
    t = 7
    tokens = jnp.arange(t)[None] % TINY.vocab_size
    other = tokens.at[0, changed].set(21)
    a, b = tiny_forward(tokens, prefix), tiny_forward(other, prefix)
    unaffected = np.arange(t) < changed if changed >= prefix else np.zeros(t, bool)
    np.testing.assert_allclose(a[0, unaffected], b[0, unaffected], atol=1e-6)
    assert not np.allclose(a[0, changed], b[0, changed])


@pytest.fixture(scope="module")
def tiny_forward(base):
    params = base

    @jax.jit
    def forward(tokens, prefix):
        mask = nn.prefix_lm_mask(prefix, tokens.shape[1])
        hidden, _ = nn.apply_transformer(params, TINY, tokens, mask=mask)
        return hidden

    return forward


def test_block_mask_for_an_action_chunk():
    # blocks: 0 = prefix (3 tokens), 1 = done token, 2 = action chunk (4 tokens)
    ids = jnp.array([0, 0, 0, 1, 2, 2, 2, 2])
    visible = jnp.array([[1, 0, 0], [1, 1, 0], [1, 0, 1]], bool)
    mask = np.asarray(nn.block_mask(ids, visible))
    assert mask[:3, :3].all() and not mask[:3, 3:].any()
    assert mask[3, :4].all() and not mask[3, 4:].any()  # done reads prefix + itself
    assert mask[4:, :3].all() and mask[4:, 4:].all() and not mask[4:, 3].any()


def test_grouped_kv_heads_equal_full_heads_with_repeated_kv_weights():
    gqa = TINY.attention
    mha = dataclasses.replace(gqa, n_kv_heads=gqa.n_heads)
    p = nn.init_attention(jax.random.key(0), gqa)
    repeat = lambda w: jnp.repeat(w.reshape(gqa.d_model, gqa.n_kv_heads, -1), 2, axis=1).reshape(
        gqa.d_model, -1
    )
    p_full = {**p, "k": {"w": repeat(p["k"]["w"])}, "v": {"w": repeat(p["v"]["w"])}}
    x = jax.random.normal(jax.random.key(1), (2, 5, gqa.d_model))
    pos = jnp.broadcast_to(jnp.arange(5), (2, 5))
    a, _ = nn.apply_attention(p, gqa, x, pos, nn.causal_mask(5))
    b, _ = nn.apply_attention(p_full, mha, x, pos, nn.causal_mask(5))
    np.testing.assert_allclose(a, b, atol=1e-6)


# ----------------------------------------------------------------------------- KV cache


@pytest.mark.parametrize("unroll", [False, True], ids=["scan", "per-layer cache"])
def test_kv_cache_decoding_gives_the_full_forward_logits(base, unroll):
    """Prefill a bidirectional prefix, then decode token by token; tolerance 1e-5 (float32).
    In both stack-cache layouts: stacked for the layer scan, and per layer (`unroll_cached`)."""
    params = base
    tokens = jax.random.randint(jax.random.key(1), (3, 9), 0, TINY.vocab_size)
    prefix, slots = 4, 12
    full_mask = nn.prefix_lm_mask(prefix, 9)
    hidden, _ = nn.apply_transformer(params, TINY, tokens, mask=full_mask)
    full = nn.lm_logits(params, TINY, hidden)

    cfg = dataclasses.replace(TINY, unroll_cached=unroll)
    cache = nn.init_stack_cache(cfg, 3, slots)
    pre_mask = jnp.pad(nn.prefix_lm_mask(prefix, prefix), ((0, 0), (0, slots - prefix)))
    step = jax.jit(lambda c, tok, m: nn.apply_transformer(params, cfg, tok, mask=m, cache=c))
    hidden, cache = step(cache, tokens[:, :prefix], pre_mask)
    got = [nn.lm_logits(params, cfg, hidden)]
    decode = jax.jit(lambda c, tok: nn.apply_transformer(params, cfg, tok, cache=c))
    for i in range(prefix, 9):
        hidden, cache = decode(cache, tokens[:, i : i + 1])
        got.append(nn.lm_logits(params, cfg, hidden))
    assert int(cache["end"]) == 9
    np.testing.assert_allclose(jnp.concatenate(got, axis=1), full, atol=1e-5, rtol=1e-5)


def test_one_layer_cache_decoding_gives_causal_attention():
    """apply_attention over its own cache (init_kv_cache, no stack): 3 tokens filled at
    once, then 3 one at a time, equal causal attention over all 6 (float32)."""
    cfg = TINY.attention
    p = nn.init_attention(jax.random.key(0), cfg)
    x = jax.random.normal(jax.random.key(1), (2, 6, cfg.d_model))
    pos = jnp.broadcast_to(jnp.arange(6), (2, 6))
    full, _ = nn.apply_attention(p, cfg, x, pos, nn.causal_mask(6))
    cache = nn.init_kv_cache(cfg, 2, 8)
    mask = lambda t0, t: nn.cache_causal_mask(pos[:, t0 : t0 + t], nn.cache_slots(cache))
    first, cache = nn.apply_attention(p, cfg, x[:, :3], pos[:, :3], mask(0, 3), cache)
    got = [first]
    for i in range(3, 6):
        y, cache = nn.apply_attention(p, cfg, x[:, i : i + 1], pos[:, i : i + 1], mask(i, 1), cache)
        got.append(y)
    assert int(cache["end"]) == 6 and cache["k"].shape == (2, cfg.n_kv_heads, 8, cfg.head_dim)
    np.testing.assert_allclose(jnp.concatenate(got, axis=1), full, atol=1e-5, rtol=1e-5)


def test_rows_of_their_own_cache_ends_decode_at_their_own_slots(base):
    """With end int32[B] and no positions or mask, row r's tokens sit at its own slots
    end_r.. (B = T = 3 here: [B] + [T] would broadcast silently to the wrong positions),
    equal to a full forward over that row's tokens. A fused causal flag is refused."""
    tokens = jax.random.randint(jax.random.key(2), (3, 9), 0, TINY.vocab_size)
    ends = jnp.array([4, 5, 6], jnp.int32)
    cache = nn.init_stack_cache(TINY, 3, 12)
    _, cache = nn.apply_transformer(base, TINY, tokens[:, :6], cache=cache)
    # rows 0 and 1 go back to slots 4 and 5 and go on with the tokens after them there
    new = jnp.stack([tokens[r, e : e + 3] for r, e in enumerate([4, 5, 6])])
    hidden, cache = nn.apply_transformer(base, TINY, new, cache={**cache, "end": ends})
    np.testing.assert_array_equal(cache["end"], ends + 3)
    for r, e in enumerate([4, 5, 6]):
        want, _ = nn.apply_transformer(base, TINY, tokens[r : r + 1, : e + 3])
        np.testing.assert_allclose(hidden[r], want[0, e:], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="is_causal"):
        nn.apply_transformer(base, TINY, new, cache=cache, is_causal=True)


# ----------------------------------------------------------------------------- LoRA


@jax.jit
def _logits(params, tokens):
    hidden, _ = nn.apply_transformer(params, TINY, tokens)
    return nn.lm_logits(params, TINY, hidden)


def test_lora_with_zero_b_equals_the_base_model(base):
    adapted = nn.add_lora(
        jax.random.key(1), base, nn.LoraConfig(targets=("q", "v", "mlp/up", "head"))
    )
    tokens = jnp.array([[3, 1, 4, 1, 5]])
    np.testing.assert_array_equal(_logits(adapted, tokens), _logits(base, tokens))
    assert adapted["layers"]["attn"]["q"]["lora_a"].shape == (TINY.n_layers, TINY.d_model, 8)
    assert "lora_a" not in adapted["layers"]["attn"]["k"]


def test_lora_merge_into_base_equals_the_adapted_forward(base):
    adapted = nn.add_lora(jax.random.key(1), base, nn.LoraConfig(rank=3, zero_init_b=False))
    tokens = jnp.array([[3, 1, 4, 1, 5]])
    merged = nn.merge_lora(adapted)
    assert jax.tree.structure(merged) == jax.tree.structure(base)
    assert not np.allclose(_logits(adapted, tokens), _logits(base, tokens))
    np.testing.assert_allclose(_logits(merged, tokens), _logits(adapted, tokens), atol=1e-5)


def test_lora_mask_trains_only_adapters_and_partition_round_trips(base):
    adapted = nn.add_lora(jax.random.key(1), base, nn.LoraConfig())
    mask = nn.lora_mask(adapted)
    names = {jax.tree_util.keystr(p) for p, m in jax.tree_util.tree_leaves_with_path(mask) if m}
    assert names and all("lora_a" in n or "lora_b" in n for n in names)
    train, frozen = nn.partition(adapted, mask)
    assert len(jax.tree.leaves(train)) == len(names)
    rebuilt = nn.combine(train, frozen)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), rebuilt, adapted))


def test_lora_with_unknown_target_names_it(base):
    with pytest.raises(ValueError, match="qkv"):
        nn.add_lora(jax.random.key(1), base, nn.LoraConfig(targets=("qkv",)))


def test_bad_configs_name_the_bad_value():
    with pytest.raises(ValueError, match="n_kv_heads=3"):
        nn.AttentionConfig(16, 4, 3, 4)
    with pytest.raises(ValueError, match="'batch'"):
        nn.NormConfig(4, "batch")
