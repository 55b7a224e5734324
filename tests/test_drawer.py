"""Drawer packing: configurations and the drawer's slide physics.

The physics tests share one compiled reset over all 16 configurations and one compiled
operator-driven simulation of the close-drawer skill, on the C engine (MJX against C on
whole drawer episodes: tests/test_engines_drawer.py).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax.data import collect
from vinejax.data import operators as ops
from vinejax.envs import base, drawer, spatial
from vinejax.types import replace

N = len(drawer.CONFIG_NAMES)
CLOSE_STEPS = 130  # the close skill takes ~6 s at the careful profile


def test_there_are_12_seen_and_4_unseen_configurations():
    assert len(drawer.SEEN) == 12 and len(drawer.UNSEEN) == 4


def test_unknown_configuration_lists_the_valid_ones(params):
    with pytest.raises(ValueError, match=r"unknown configuration 'seen/A/box/tuna'.*unseen/mug"):
        base.config_ids(params, ["seen/A/box/tuna"])


def test_unknown_strategy_is_named():
    with pytest.raises(ValueError, match="'stack'.*pick, push, leave"):
        drawer.plan("stack")


def test_scene_keeps_contact_slots_small():
    mj, _, _ = drawer.make_model()
    assert base.contact_slots(mj) <= 60 and mj.nv == 21


@pytest.fixture(scope="module")
def params():
    return drawer.make_params(engine="c", threads=1)


@pytest.fixture(scope="module")
def states(params):
    reset = jax.jit(jax.vmap(drawer.reset, in_axes=(None, 0, 0)))
    ids = base.config_ids(params, drawer.CONFIG_NAMES)
    return reset(params, jax.random.split(jax.random.key(0), N), ids)


def test_a_batch_mixing_all_16_configurations_steps_in_one_jit(close_runs):
    _, _, traj = close_runs  # one jitted step function over all 16 configurations
    obs = traj.obs[:, 1]
    assert obs.shape == (N, drawer.OBS_DIM) and np.all(np.isfinite(traj.obs))
    view = drawer.unpack_obs(obs)
    kinds = np.asarray(view["class_id"][:, 1])
    assert {drawer.CLASSES[k] for k in kinds} == set(drawer.DISTRACTORS)
    np.testing.assert_allclose(view["opening"][3:], drawer.OPEN, atol=2e-3)
    # untouched scenes keep every distractor in the tray and every target on the table
    tray_x = view["pos"][3:, 1, 0] - view["pos"][3:, 2, 0]
    assert np.all((tray_x > 0) & (tray_x < drawer.OPEN)) and np.all(view["pos"][3:, 0, 2] < 0.01)


def _move_distractor_to_table(states, lay):
    adr = lay.object_qpos[1]
    qpos = states.data.qpos.at[:, adr : adr + 3].set(jnp.array([0.25, 0.35, 0.0005]))
    return replace(states, data=states.data.replace(qpos=qpos))


def _stack_target_on_distractor(states, lay):
    """The target resting on the distractor box: taller than the cabinet opening."""
    t, d = lay.object_qpos
    top = states.data.qpos[:, d : d + 3] + jnp.array([0.0, 0.0, 0.049])
    qpos = (
        states.data.qpos.at[:, t : t + 3]
        .set(top)
        .at[:, t + 3 : t + 7]
        .set(states.data.qpos[:, d + 3 : d + 7])
    )
    return replace(states, data=states.data.replace(qpos=qpos))


@pytest.fixture(scope="module")
def close_runs(params, states):
    """All 16 configurations; slots 0-2 hold seen/A/box/spam scenes: 0 an empty tray that
    the operator closes, 1 untouched, 2 a target stacked on the box that it tries to close.
    The other slots stay untouched (empty plans)."""
    lay = drawer.layout()
    a = jax.tree.map(lambda x: x[0], states)
    empty = _move_distractor_to_table(jax.tree.map(lambda x: x[None], a), lay)
    stacked = _stack_target_on_distractor(jax.tree.map(lambda x: x[None], a), lay)
    batch = jax.tree.map(
        lambda s, e, k, full: full.at[0].set(e[0]).at[1].set(s).at[2].set(k[0]),
        a,
        empty,
        stacked,
        states,
    )
    close, n = drawer.plan("leave")
    close = jnp.zeros_like(close).at[0].set(close[n - 1])  # the close edge alone
    lens = jnp.zeros(N, jnp.int32).at[0].set(1).at[2].set(1)
    init = jax.vmap(
        lambda k, s, plen: ops.init(
            k, ops.PROFILES["nominal"], close, plen, ops.view_of(s.data, s.info)
        )
    )
    op = init(jax.random.split(jax.random.key(1), N), batch, lens)
    outcome, traj = collect.simulate(drawer, params, batch, op, CLOSE_STEPS, record=True)
    return batch, outcome, traj


def test_the_drawer_closes_when_pushed_with_nothing_protruding(close_runs):
    _, outcome, traj = close_runs
    opening = np.asarray(drawer.unpack_obs(traj.obs)["opening"])
    assert opening[0, -1] < drawer.CLOSED_TOL, opening[0, -1]


def test_the_drawer_stays_open_untouched(close_runs):
    _, _, traj = close_runs
    opening = np.asarray(drawer.unpack_obs(traj.obs)["opening"])
    np.testing.assert_allclose(opening[1], drawer.OPEN, atol=1e-3)


def _tops_above_tray_floor(view):
    """Top of each object's box above the tray floor, in the tray frame: [B, T, 3]; -inf
    for an object whose centre is outside the tray's footprint."""
    rot = spatial.quat_matrix(view["quat"])  # [B, T, 3, 3, 3]
    tray_rot, tray_pos = rot[..., 2, :, :], view["pos"][..., 2, :]
    local = jnp.einsum("btji,btnj->btni", tray_rot, view["pos"] - tray_pos[..., None, :])
    rel = jnp.einsum("btji,btnjk->btnik", tray_rot, rot)
    # bottom-centre origins: the centre is half a height up the object's own z axis
    centre_z = local[..., 2] + rel[..., 2, 2] * view["size"][..., 2]
    extent_z = jnp.einsum("btnk,btnk->btn", jnp.abs(rel[..., 2, :]), view["size"])
    x, y = local[..., 0], local[..., 1]
    inside = (
        (x > drawer.WALL)
        & (x < drawer.TRAY_DEPTH - drawer.WALL)
        & (jnp.abs(y) < drawer.TRAY_HALF_WIDTH - drawer.WALL)
    )
    return jnp.where(inside, centre_z + extent_z - drawer.FLOOR, -jnp.inf)


def test_the_drawer_never_shuts_over_a_protruding_object(close_runs):
    """A target stacked on the box rises above the cabinet opening: pushing the drawer
    either stalls against it (a drawer_blocked failure) or knocks it down first."""
    _, outcome, traj = close_runs
    view = drawer.unpack_obs(traj.obs)
    tops = np.asarray(_tops_above_tray_floor(view))[2, :, 0]
    opening = np.asarray(view["opening"][2])
    assert tops[1] > drawer.PLATE_GAP - drawer.FLOOR  # it does protrude at the start
    shut = opening < drawer.CLOSED_TOL
    assert not np.any(shut & (tops > drawer.PLATE_GAP - drawer.FLOOR))
    assert bool(outcome.failure[2])  # blocked, or shut with the target not packed
