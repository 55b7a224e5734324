"""vinejax.hostcall: host functions behind an XLA FFI custom call, kept by the persistent cache."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from monitoring import CACHE_HIT, CACHE_MISS, jax_events

from vinejax import hostcall


def _affine(x, flags, counts):
    """Host side: float, bool and int buffers in; the result of each kind out."""
    return [2.0 * x + 1.0, ~flags, counts + np.int32(x.shape[0] if x.ndim > 1 else 1)]


def _program(x, flags, counts):
    shapes = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (x, flags, counts)]
    return hostcall.call("test.affine", _affine, shapes, x, flags, counts)


def test_a_call_returns_the_host_results_inside_jit_and_vmap():
    x = jnp.arange(12, dtype=jnp.float32).reshape(4, 3)
    flags = jnp.array([True, False, True, False])
    counts = jnp.arange(4, dtype=jnp.int32)
    y, f, c = jax.jit(jax.vmap(_program))(x, flags, counts)
    np.testing.assert_array_equal(y, 2 * np.asarray(x) + 1)
    np.testing.assert_array_equal(f, ~np.asarray(flags))
    # broadcast_all: the host function saw the whole batch of 4 in one call
    np.testing.assert_array_equal(c, np.arange(4) + 4)
    assert (y.dtype, f.dtype, c.dtype) == (jnp.float32, jnp.bool_, jnp.int32)


def test_an_exception_on_the_host_is_raised_with_its_key_and_message():
    def broken(x):
        raise ValueError("the host function failed on purpose")

    shapes = [jax.ShapeDtypeStruct((3,), jnp.float32)]
    with pytest.raises(Exception, match="ValueError: the host function failed on purpose"):
        jax.block_until_ready(
            jax.jit(lambda x: hostcall.call("test.broken", broken, shapes, x))(jnp.ones(3))
        )


def test_an_unbound_key_and_a_wrong_result_are_named():
    shape = jax.ShapeDtypeStruct((3,), jnp.float32)
    unbound = jax.ffi.ffi_call(hostcall.TARGET, [shape])
    with pytest.raises(Exception, match="no host function is bound to 'test.nobody'"):
        jax.block_until_ready(jax.jit(lambda x: unbound(x, key="test.nobody"))(jnp.ones(3)))
    wrong = lambda x: [np.zeros(4, np.float32)]
    with pytest.raises(Exception, match=r"test.wrong: result 0 has shape \(4,\), expected \(3,\)"):
        jax.block_until_ready(
            jax.jit(lambda x: hostcall.call("test.wrong", wrong, [shape], x))(jnp.ones(3))
        )
    wider = lambda x: [np.zeros(3, np.float64)]
    with pytest.raises(Exception, match="test.wider: result 0 has dtype float64, expected float32"):
        jax.block_until_ready(
            jax.jit(lambda x: hostcall.call("test.wider", wider, [shape], x))(jnp.ones(3))
        )


def test_a_program_with_a_host_call_is_kept_by_the_persistent_cache():
    """What `jax.pure_callback` prevents: the compiled program is written to the cache,
    and a fresh process (here: JAX's in-memory caches cleared) loads it."""

    def host_call_cache_probe(x, flags, counts):  # a program of its own: its cache entry
        return jax.vmap(_program)(x, flags, counts)[0].sum() * 3.0

    threshold = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # a tiny program
    try:
        args = (jnp.ones((5, 2), jnp.float32), jnp.ones(5, bool), jnp.zeros(5, jnp.int32))
        expected = jax.jit(host_call_cache_probe)(*args)
        jax.clear_caches()
        with jax_events() as events:
            again = jax.jit(host_call_cache_probe)(*args)
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", threshold)
    assert float(again) == float(expected) == 5 * 2 * 3 * 3.0
    cache = pathlib.Path(jax.config.jax_compilation_cache_dir)
    assert list(cache.glob("jit_host_call_cache_probe-*")), f"no entry in {cache}"
    assert CACHE_HIT in events and CACHE_MISS not in events, events


def test_an_accelerator_program_falls_back_to_pure_callback(monkeypatch):
    """Where the program is not for a CPU the handler cannot read its buffers: the call
    lowers to a pure_callback instead (the platform faked here; the results are the same)."""
    monkeypatch.setattr(hostcall, "_default_platform", lambda: "gpu")
    x = jnp.arange(6, dtype=jnp.float32).reshape(2, 3)
    flags, counts = jnp.array([True, False]), jnp.zeros(2, jnp.int32)
    text = jax.jit(jax.vmap(_program)).lower(x, flags, counts).as_text()
    assert hostcall.TARGET not in text and "callback" in text
    y, f, c = jax.jit(jax.vmap(_program))(x, flags, counts)
    np.testing.assert_array_equal(y, 2 * np.asarray(x) + 1)
    np.testing.assert_array_equal(c, [2, 2])
