"""JAX monitoring events recorded around a block (compiles, persistent-cache hits)."""

from __future__ import annotations

import contextlib

import jax

CACHE_HIT = "/jax/compilation_cache/cache_hits"
CACHE_MISS = "/jax/compilation_cache/cache_misses"


@contextlib.contextmanager
def jax_events():
    """Names of the JAX monitoring events (plain and timed) recorded inside the block."""
    seen = []
    plain = lambda event, **_: seen.append(event)
    timed = lambda event, secs, **_: seen.append(event)
    jax.monitoring.register_event_listener(plain)
    jax.monitoring.register_event_duration_secs_listener(timed)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_listener(plain)
        jax.monitoring.unregister_event_duration_listener(timed)
