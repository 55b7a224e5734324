"""Every failure cause, produced by a crafted episode; the graded paths fail for their
documented causes under the nominal hidden variation; ground truth at both levels.

All on the C engine (one thread): what is tested is the tasks' predicates and physics."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax.data import collect, ground_truth, report
from vinejax.envs import base, drawer, plug, spatial
from vinejax.types import replace

pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def plug_env():
    params = plug.make_params(engine="c", threads=1, hidden=plug.NOMINAL_HIDDEN)
    return plug, params, jax.jit(plug.reset), jax.jit(plug.step)


@pytest.fixture(scope="module")
def drawer_env():
    params = drawer.make_params(engine="c", threads=1, hidden=drawer.NOMINAL_HIDDEN)
    return drawer, params, jax.jit(drawer.reset), jax.jit(drawer.step)


def _crafted(env, config: str, qpos_edit=None, qvel_edit=None, info=None, steps: int = 30) -> str:
    """The cause that ends an episode started from a reset of `config` with its qpos / qvel
    edited (functions of the array) and info fields replaced, holding the home action."""
    task, params, reset, step = env
    state = reset(params, jax.random.key(3), task.CONFIG_NAMES.index(config))
    qpos = state.data.qpos if qpos_edit is None else qpos_edit(state.data.qpos)
    data = base.make_data(params, qpos, state.data.ctrl)
    if qvel_edit is not None:
        data = data.replace(qvel=qvel_edit(data.qvel))
    info = {**state.info, **(info or {})}
    state = replace(state, data=base.forward(params, data, info), info=info)
    for _ in range(steps):
        state = step(params, state, task.home_action())
        if bool(state.done):
            break
    assert bool(state.failure), f"no failure within {steps} steps"
    return base.failure_causes(task.TASK)[int(state.info["cause"])]


def _set(qpos, adr, values):
    return qpos.at[adr : adr + len(values)].set(jnp.asarray(values, qpos.dtype))


SMALL = plug.CHARGERS.index("small")


def test_plug_causes_come_from_crafted_episodes(plug_env):
    lay = plug.layout()
    small = lay.charger_qpos[SMALL]
    strip = lay.strip_qpos
    lying = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])  # 90 deg about x

    def on_strip(q):  # resting on its plug on the strip top, beyond the last pocket
        x, y, yaw = (float(q[a]) for a in strip)
        off = spatial.yaw_matrix(jnp.float32(yaw)) @ jnp.array([0.0, 0.085, 0.0])
        return _set(q, small, [x + float(off[0]), y + float(off[1]), plug.STRIP_TOP + 0.001])

    cases = {
        "off_table": lambda q: _set(q, small, [plug.TABLE_X[1] + 0.05]),
        "tipped": lambda q: _set(q, small + 3, lying),
        "strip_displaced": lambda q: q.at[strip[0]].add(0.03),
        "jammed": on_strip,
    }
    for cause, edit in cases.items():
        assert _crafted(plug_env, "seen/A/3s", edit) == cause
    assert _crafted(plug_env, "seen/A/3s", info={"step_limit": jnp.int32(3)}) == "timeout"
    speed = lambda v: v.at[lay.charger_qvel[SMALL]].set(1e3)
    assert _crafted(plug_env, "seen/A/3s", qvel_edit=speed) == "diverged"


def test_drawer_causes_come_from_crafted_episodes(drawer_env):
    lay = drawer.layout()
    target, distractor = lay.object_qpos

    def standing_at_the_edge(q):  # the box on its end, where the cabinet top will hit it
        _, params, reset, _ = drawer_env
        s = reset(params, jax.random.key(3), 0)
        tray_o, tray_r = s.data.xpos[lay.tray_body], s.data.xmat[lay.tray_body].reshape(3, 3)
        half_x, half_y, _ = drawer.NOMINAL_HALF["box"]
        # its far face 2 mm short of the cabinet's front edge, its top above the opening
        local = jnp.array([drawer.OPEN - 0.002 - half_x, 0.0, drawer.FLOOR + half_y + 0.001])
        on_end = jnp.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])
        quat = spatial.quat_mul(s.data.xquat[lay.tray_body], on_end)
        return _set(_set(q, distractor, tray_o + tray_r @ local), distractor + 3, quat)

    assert _crafted(drawer_env, "seen/A/box/spam", lambda q: _set(q, target, [0.85])) == "off_table"
    shut = lambda q: q.at[lay.drawer_qpos].set(0.0)
    assert _crafted(drawer_env, "seen/A/box/spam", shut) == "closed_without_target"
    assert _crafted(drawer_env, "seen/A/box/spam", standing_at_the_edge) == "drawer_blocked"


def _outcomes(task, params, runs, key=5):
    """(success, cause names) per run of (configuration, path name) pairs, one batch."""
    configs = tuple(dict.fromkeys(c for c, _ in runs))
    plans = {p.name: p for p in collect.task_paths(task, configs)}
    ids = jnp.asarray([task.CONFIG_NAMES.index(c) for c, _ in runs], jnp.int32)
    inputs = (
        jax.random.split(jax.random.key(key), len(runs)),
        ids,
        jnp.arange(len(runs), dtype=jnp.int32) % 4,  # the operator profiles in turn
        jnp.asarray(np.stack([plans[p].plan for _, p in runs])),
        jnp.asarray([plans[p].plan_len for _, p in runs], jnp.int32),
    )
    out, _ = collect.rollout(task, params, *inputs, params.max_steps)
    names = base.failure_causes(task.TASK)
    cause = [names[c] if c >= 0 else None for c in np.asarray(out.cause)]
    return np.asarray(out.success), cause


N = 12  # episodes per batch everywhere below: one compile per program


def test_graded_paths_fail_for_their_documented_causes_under_the_nominal_variation(
    plug_env, drawer_env
):
    _, params, _, _ = plug_env
    # the 88 mm rectangular body seated first covers socket 1: the small charger is pressed
    # onto the overhang (and jams there or shoves the strip); seated last it slides over
    runs = [("seen/A/2s", "2s/small>rectangular"), ("seen/A/2s", "2s/rectangular>small")] * 4
    success, cause = _outcomes(plug, params, runs)
    assert success[0::2].mean() >= 0.75 and not success[1::2].any()
    assert set(cause[1::2]) <= {"jammed", "strip_displaced"}, cause
    _, params, _, _ = drawer_env
    # a can pushed back on a 2.5 deg tray mostly rolls to the front wall: the drawer is
    # blocked while the target goes in; left centred, a box leaves no room beside it
    success, cause = _outcomes(drawer, params, [("seen/A/can/salmon", "can/push")] * N)
    pushed = [c for c in cause if c is not None]
    assert success.mean() < 0.5, cause
    assert pushed.count("drawer_blocked") > len(pushed) / 2, cause
    success, cause = _outcomes(drawer, params, [("seen/A/box/salmon", "box/leave")] * N)
    assert not success.any()
    assert set(cause) <= {"drawer_blocked", "closed_without_target"}, cause


def test_ground_truth_continuations_follow_the_prefix_and_agree_with_empirical_rates(drawer_env):
    _, nominal, _, _ = drawer_env
    params = drawer.make_params(engine="c", threads=1)  # the collection's hidden variation
    config = "seen/B/box/salmon"
    pick = (drawer.PICK, drawer.D, 0)
    only = ground_truth.continuations(drawer, params, config, [pick], n=N, key=jax.random.key(1))
    assert [r.path for r in only] == ["box/pick"] and only[0].n == N
    with pytest.raises(ValueError, match="no drawer path of 'seen/B/box/salmon' begins with"):
        ground_truth.continuations(drawer, params, config, [(drawer.CLOSE, 2, 0)], n=1)

    # level 1 against an independent sample (other keys): each path's two rates lie within
    # reach of each other's intervals
    n = N // 3
    rates = ground_truth.continuations(drawer, params, config, n=n, key=jax.random.key(2))
    runs = [(config, r.path) for r in rates] * n
    success, _ = _outcomes(drawer, params, runs, key=9)
    for i, r in enumerate(rates):
        lo, hi = report.wilson(int(success[i :: len(rates)].sum()), n)
        assert r.ci_low <= hi and lo <= r.ci_high, (r, success[i :: len(rates)])

    # level 2 keeps the state's own hidden variation: a box left centred leaves (almost) no
    # room beside it, whatever the operators do
    state = jax.jit(drawer.reset)(nominal, jax.random.key(4), drawer.CONFIG_NAMES.index(config))
    plans, lens = zip(*(drawer.plan(s) for s in ("push", "leave")))
    push, leave = ground_truth.from_state(
        drawer, nominal, state, plans, lens, N // 2, jax.random.key(6)
    )
    assert push.n == leave.n == N // 2
    assert push.p >= 0.75 and leave.p <= 0.2, (push, leave)


def test_level_2_of_several_states_is_level_2_of_each(drawer_env):
    """from_states runs the states' continuations in fixed batches (here two of N): each
    state's Rates are from_state's with its own key, whatever the batch mates."""
    _, nominal, _, _ = drawer_env
    config = drawer.CONFIG_NAMES.index("seen/B/box/salmon")
    reset = jax.jit(jax.vmap(drawer.reset, in_axes=(None, 0, None)))
    states = reset(nominal, jax.random.split(jax.random.key(5), 2), config)
    plans, lens = (np.stack(x) for x in zip(*(drawer.plan(s) for s in ("push", "pick"))))
    keys = jax.random.split(jax.random.key(7), 2)
    both = ground_truth.from_states(
        drawer, nominal, states, np.stack([plans] * 2), np.stack([lens] * 2), N // 2, keys, N
    )
    for e in range(2):
        state = jax.tree.map(lambda a, e=e: a[e], states)
        alone = ground_truth.from_state(drawer, nominal, state, plans, lens, N // 2, keys[e])
        assert both[e] == alone, (e, both[e], alone)
    with pytest.raises(ValueError, match="disagree"):
        ground_truth.from_states(drawer, nominal, states, plans[None], lens[None], 1, keys)
