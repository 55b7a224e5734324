"""Environments: kinematics, camera, configurations, MJX vs MuJoCo C, divergence handling.

MJX compiles are the slow part on CPU: every MJX test here shares one compiled,
vmapped auto-reset step over a batch holding all 12 plug configurations.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vinejax import runtime
from vinejax.envs import base, camera, plug, robot
from vinejax.types import replace

N_CONFIGS = len(plug.CONFIG_NAMES)


# ----------------------------------------------------------------------------- kinematics


@pytest.fixture(scope="module")
def arm_model():
    return mujoco.MjModel.from_xml_string(plug.scene_xml())


def test_forward_kinematics_matches_mujoco(arm_model):
    data = mujoco.MjData(arm_model)
    lay = plug.layout()
    lo, hi = map(np.asarray, robot.joint_limits())
    fk = jax.jit(robot.forward_kinematics)
    for q in np.random.default_rng(0).uniform(lo, hi, (20, 6)):
        data.qpos[list(lay.arm_qpos)] = q
        mujoco.mj_kinematics(arm_model, data)
        pos, rot = fk(jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(pos, data.site_xpos[lay.tool_site], atol=2e-6)
        np.testing.assert_allclose(rot, data.site_xmat[lay.tool_site].reshape(3, 3), atol=2e-6)


def test_ik_reaches_200_random_reachable_poses_within_3mm_and_3deg():
    # reachable poses: forward kinematics of random elbow-up configurations
    lo = jnp.array([-2.4, -0.3, -1.2, -1.5, -0.2, -2.8])
    hi = jnp.array([2.4, 1.2, 0.8, 1.5, 1.9, 2.8])
    q = jax.random.uniform(jax.random.key(0), (200, 6), minval=lo, maxval=hi)
    pos, rot = jax.vmap(robot.forward_kinematics)(q)
    q_ik, _ = jax.jit(jax.vmap(robot.solve_ik))(pos, rot)
    got_pos, got_rot = jax.vmap(robot.forward_kinematics)(q_ik)
    pos_err = np.linalg.norm(np.asarray(got_pos - pos), axis=1)
    rel = np.einsum("nji,njk->nik", np.asarray(got_rot), np.asarray(rot))
    ang_err = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    lo_np, hi_np = map(np.asarray, robot.joint_limits())
    assert np.all((np.asarray(q_ik) >= lo_np - 1e-6) & (np.asarray(q_ik) <= hi_np + 1e-6))
    assert pos_err.max() < 0.003, pos_err.max()
    assert ang_err.max() < 3.0, ang_err.max()


def test_top_down_rotation_points_down_and_opens_across_yaw():
    r = np.asarray(robot.top_down_rotation(jnp.float32(0.3)))
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
    assert np.isclose(np.arctan2(r[1, 0], r[0, 0]), 0.3, atol=1e-6)


# ----------------------------------------------------------------------------- camera


def test_camera_matches_the_mujoco_camera(arm_model):
    cam = camera.default_camera()
    data = mujoco.MjData(arm_model)
    mujoco.mj_forward(arm_model, data)
    i = arm_model.camera("scene").id
    np.testing.assert_allclose(data.cam_xpos[i], cam.pos, atol=1e-5)
    mj_rot = data.cam_xmat[i].reshape(3, 3)  # MuJoCo: x right, y up, looking along -z
    np.testing.assert_allclose(mj_rot[:, 0], cam.rot[:, 0], atol=1e-5)
    np.testing.assert_allclose(mj_rot[:, 1], -cam.rot[:, 1], atol=1e-5)
    assert np.isclose(arm_model.cam_fovy[i], camera.fovy_deg(cam), atol=1e-4)


def test_projection_is_a_pinhole():
    cam = camera.look_at((1.0, 0.0, 1.0), (0.0, 0.0, 0.0), fovy_deg=60.0, width=200, height=100)
    uv, depth = camera.project(cam, jnp.array([[0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [100.0, 50.0], atol=1e-4)  # target at the principal point
    assert np.isclose(depth[0], np.sqrt(2.0), atol=1e-5)
    # a point above the target appears higher in the image (smaller v)
    (u, v), _ = camera.project(cam, jnp.array([0.0, 0.0, 0.1]))
    assert v < 50.0 and np.isclose(u, 100.0, atol=1e-4)


def test_projected_box_contains_every_projected_corner():
    cam = camera.default_camera()
    pos, rot, half = jnp.array([0.4, 0.1, 0.02]), jnp.eye(3), jnp.array([0.02, 0.04, 0.02])
    box = camera.project_box(cam, pos, rot, half)
    uv, _ = camera.project(cam, camera.box_corners(pos, rot, half))
    assert jnp.all(uv >= box[:2] - 1e-4) and jnp.all(uv <= box[2:] + 1e-4)
    assert jnp.all(box[2:] > box[:2])


# ----------------------------------------------------------------------------- configurations


def test_there_are_9_seen_and_3_unseen_configurations():
    assert len(plug.SEEN) == 9 and len(plug.UNSEEN) == 3
    assert len(set(plug.CONFIG_NAMES)) == 12


def test_unknown_configuration_name_lists_the_valid_ones(params):
    with pytest.raises(
        ValueError, match=r"unknown configuration 'seen/D/3s'.*seen/A/3s.*unseen/charger_shape"
    ):
        base.config_ids(params, ["seen/A/3s", "seen/D/3s"])


def test_scene_keeps_contact_slots_small(arm_model):
    assert base.contact_slots(arm_model) <= 60


# ----------------------------------------------------------------------------- MJX


@pytest.fixture(scope="module")
def params():
    return plug.make_params()


@pytest.fixture(scope="module")
def batch(params):
    """One compiled vmapped auto-reset step over all 12 configurations, and its first states.

    The states come out of the step's own reset: a batch of finished blank states (a
    finished episode does not move) restarts as reset(params, key, config_id) would, so
    MJX's reset is not compiled a second time on its own (a minute or more on a CPU)."""
    ids = base.config_ids(params, plug.CONFIG_NAMES)
    keys = jax.random.split(jax.random.key(0), N_CONFIGS)
    step_auto = jax.jit(
        jax.vmap(base.auto_reset(plug.reset, plug.step), in_axes=(None, 0, 0, 0, 0)),
        compiler_options=runtime.MJX_COMPILER_OPTIONS,
    )
    shapes = jax.eval_shape(jax.vmap(plug.reset, in_axes=(None, 0, 0)), params, keys, ids)
    blank = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    blank = replace(blank, done=jnp.ones_like(blank.done), info={**blank.info, "config_id": ids})
    # committed to the device, as the step's own outputs are: the later calls then have the
    # same argument shardings and reuse this compile
    blank = jax.device_put(blank, jax.devices()[0])
    stats = jax.vmap(lambda _: base.EpisodeStats.zeros())(ids)
    actions = jax.vmap(lambda _: plug.home_action())(ids)
    states, _, finished, _ = step_auto(params, blank, stats, actions, keys)
    assert bool(jnp.all(finished))
    return step_auto, states, stats


def test_a_batch_mixing_all_12_configurations_steps_in_one_jit(params, batch):
    step_auto, states, stats = batch
    actions = jax.vmap(lambda _: plug.home_action())(jnp.arange(N_CONFIGS))
    keys = jax.random.split(jax.random.key(1), N_CONFIGS)
    out, stats, finished, _ = step_auto(params, states, stats, actions, keys)
    assert out.obs.shape == (N_CONFIGS, plug.OBS_DIM)
    assert np.all(np.isfinite(out.obs)) and not np.any(finished)
    np.testing.assert_array_equal(out.step, 1)
    # the configurations really differ: socket count, the tall unseen charger, strip colour
    n_sockets = np.asarray(out.obs[:, -1])
    assert set(n_sockets) == {2.0, 3.0}
    lay = plug.layout()
    heights = np.asarray(out.info["geom_size"][:, lay.small_body_geom, 2])
    assert heights[plug.CONFIG_NAMES.index("unseen/charger_shape")] > heights[0]


def test_c_engine_resets_to_the_states_mjx_resets_to(batch):
    """Same seeds, every configuration: the C engine's mj_forward gives MJX's kinematics
    (closed-loop episodes on both engines: tests/test_engines_plug.py)."""
    _, states, _ = batch
    c_params = plug.make_params(engine="c", threads=1)
    ids = base.config_ids(c_params, plug.CONFIG_NAMES)
    keys = jax.random.split(jax.random.key(0), N_CONFIGS)
    c = jax.jit(jax.vmap(plug.reset, in_axes=(None, 0, 0)))(c_params, keys, ids)
    np.testing.assert_allclose(np.asarray(c.obs), np.asarray(states.obs), atol=1e-5)
    for field in ("xpos", "geom_xpos", "site_xpos", "xmat"):
        np.testing.assert_allclose(
            np.asarray(getattr(c.data, field)), np.asarray(getattr(states.data, field)), atol=1e-5
        )


def test_a_diverged_environment_fails_and_resets_alone(params, batch):
    step_auto, states, stats = batch
    actions = jax.vmap(lambda _: plug.home_action())(jnp.arange(N_CONFIGS))
    keys = jax.random.split(jax.random.key(4), N_CONFIGS)
    clean, _, _, _ = step_auto(params, states, stats, actions, keys)
    bad = 3
    qvel = states.data.qvel.at[bad, 0].set(jnp.nan)
    poisoned = replace(states, data=states.data.replace(qvel=qvel))
    out, new_stats, finished, final = step_auto(params, poisoned, stats, actions, keys)
    assert bool(final.failure[bad]) and bool(final.info["diverged"][bad]) and bool(finished[bad])
    assert int(out.step[bad]) == 0 and np.all(np.isfinite(np.asarray(out.data.qvel[bad])))
    assert int(new_stats.failures[bad]) == 1 and int(new_stats.failures.sum()) == 1
    others = np.arange(N_CONFIGS) != bad
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(clean)):
        np.testing.assert_array_equal(np.asarray(a)[others], np.asarray(b)[others])


def test_finished_episodes_are_absorbing(params, batch):
    step_auto, states, stats = batch
    done = replace(states, done=jnp.ones_like(states.done), success=jnp.ones_like(states.done))
    actions = jax.vmap(lambda _: plug.home_action().at[0].set(1.0))(jnp.arange(N_CONFIGS))
    keys = jax.random.split(jax.random.key(5), N_CONFIGS)
    out, new_stats, finished, final = step_auto(params, done, stats, actions, keys)
    # the step itself moved nothing; the wrapper then counted and restarted each episode
    np.testing.assert_array_equal(np.asarray(final.data.qpos), np.asarray(done.data.qpos))
    assert bool(jnp.all(final.success)) and bool(jnp.all(finished))
    np.testing.assert_array_equal(new_stats.successes, 1)
    np.testing.assert_array_equal(out.step, 0)


def test_episode_recording_writes_an_rrd_file(tmp_path, params, batch, arm_model):
    from vinejax.viz.episode import record_episode

    _, states, _ = batch
    qpos = np.repeat(np.asarray(states.data.qpos[:1]), 3, axis=0)
    path = record_episode(
        tmp_path / "ep.rrd",
        arm_model,
        qpos,
        0.05,
        geom_size=np.asarray(states.info["geom_size"][0]),
        labels={0: "grasp round"},
    )
    assert path.stat().st_size > 1000 and path.read_bytes()[:4] == b"RRF2"
    with pytest.raises(ValueError, match="qpos must be"):
        record_episode(tmp_path / "bad.rrd", arm_model, qpos[:, :5], 0.05)
    assert not (tmp_path / "bad.rrd").exists()
