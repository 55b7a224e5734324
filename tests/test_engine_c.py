"""The MuJoCo C engine on its own: reproducible, divergence-safe, chosen by the platform."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from monitoring import CACHE_HIT, CACHE_MISS, jax_events

from vinejax.data import collect
from vinejax.envs import base, engine, plug
from vinejax.types import replace

N_STEPS = 60


@pytest.fixture(scope="module")
def schedule():
    return collect.balanced_schedule(plug, 4, ("seen/A/2s", "seen/B/3s"))


def _rollout(params, schedule, seed=0):
    n = len(schedule)
    out, traj = collect.rollout(
        plug,
        params,
        jax.random.split(jax.random.key(seed), n),
        jnp.asarray(schedule.config_ids),
        jnp.asarray(schedule.profile_ids),
        jnp.asarray(schedule.plans),
        jnp.asarray(schedule.plan_lens),
        n_steps=N_STEPS,
        record=True,
    )
    return jax.tree.map(np.asarray, (out, traj))


@pytest.fixture(scope="module")
def params():
    return plug.make_params(engine="c", threads=1)


def test_one_seed_gives_bit_identical_episodes(params, schedule):
    a, b = _rollout(params, schedule), _rollout(params, schedule)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    # and the episodes really moved the arm
    assert np.abs(a[1].obs[:, -1, :6] - a[1].obs[:, 0, :6]).max() > 0.05


def test_thread_count_does_not_change_a_bit(params, schedule):
    two = plug.make_params(engine="c", threads=2)
    for x, y in zip(
        jax.tree.leaves(_rollout(params, schedule)), jax.tree.leaves(_rollout(two, schedule))
    ):
        np.testing.assert_array_equal(x, y)


def test_another_seed_gives_other_episodes(params, schedule):
    a, b = _rollout(params, schedule, 0), _rollout(params, schedule, 1)
    assert not np.array_equal(a[1].obs, b[1].obs)


def test_a_diverged_environment_fails_alone_and_keeps_its_last_good_state(params):
    ids = base.config_ids(params, ["seen/A/2s", "seen/B/3s", "seen/C/2s"])
    reset = jax.jit(jax.vmap(plug.reset, in_axes=(None, 0, 0)))
    step = jax.jit(jax.vmap(plug.step, in_axes=(None, 0, 0)))
    states = reset(params, jax.random.split(jax.random.key(0), 3), ids)
    actions = jax.vmap(lambda _: plug.home_action())(jnp.arange(3))
    clean = step(params, states, actions)
    bad = 1
    qvel = states.data.qvel.at[bad, 0].set(jnp.nan)
    out = step(params, replace(states, data=states.data.replace(qvel=qvel)), actions)
    assert bool(out.failure[bad]) and bool(out.info["diverged"][bad]) and bool(out.done[bad])
    np.testing.assert_array_equal(np.asarray(out.data.qpos[bad]), np.asarray(states.data.qpos[bad]))
    others = np.arange(3) != bad
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(clean)):
        np.testing.assert_array_equal(np.asarray(a)[others], np.asarray(b)[others])
    # absorbing: a further step does not move the failed environment
    again = step(params, out, actions)
    np.testing.assert_array_equal(np.asarray(again.data.qpos[bad]), np.asarray(out.data.qpos[bad]))


def test_engines_of_one_scene_share_one_compiled_rollout(params, schedule):
    """make_params builds a fresh engine each call; one of the same scene and thread
    count is equal to it, so the rollout compiled for `params` serves it unchanged."""
    other = plug.make_params(engine="c", threads=1)
    assert other.c_engine is not params.c_engine
    assert other.c_engine == params.c_engine and hash(other.c_engine) == hash(params.c_engine)
    assert plug.make_params(engine="c", threads=2).c_engine != params.c_engine
    want = _rollout(params, schedule)
    compiles = []
    listener = lambda event, secs, **_: compiles.append(event)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        got = _rollout(other, schedule)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert "/jax/core/compile/backend_compile_duration" not in compiles
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_default_engine_follows_the_platform():
    assert engine.default_engine() == (engine.C if jax.default_backend() == "cpu" else engine.MJX)


def test_an_unknown_engine_is_named():
    with pytest.raises(ValueError, match=r"unknown engine 'bullet'; valid: mjx, c"):
        plug.make_params(engine="bullet")


def test_a_fresh_process_loads_the_rollout_from_the_persistent_cache(params, schedule):
    """The physics host call names only a key (vinejax/hostcall.py), so the rollout is
    cacheable: with JAX's in-memory caches cleared, as in a new process, it loads
    instead of compiling, and gives the same episodes. Last in this file: the clear
    costs the tests after it a reload."""
    expected = _rollout(params, schedule)
    jax.clear_caches()
    with jax_events() as events:
        again = _rollout(params, schedule)
    # the rollout's program came from the cache (one with a pure_callback never does)
    assert CACHE_HIT in events and CACHE_MISS not in events, events
    for x, y in zip(jax.tree.leaves(expected), jax.tree.leaves(again)):
        np.testing.assert_array_equal(x, y)
