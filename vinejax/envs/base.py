"""The environment protocol shared by all task families.

A task module (`plug`, `drawer`) provides

    make_params(..., engine)      -> EnvParams        (host side, once: builds and compiles nothing)
    reset(params, key, config_id) -> EnvState         (pure, single environment)
    step(params, state, action)   -> EnvState         (pure, single environment)

The physics engine (`mjx` or MuJoCo C, `envs/engine.py`) is a static part of
`EnvParams`; tasks reach it only through `make_data`, `forward` and `advance` here.

and vectorises with `jax.vmap` over (key, config_id) and (state, action). One
control step (20 Hz) runs `substeps` physics steps of `sim_dt` inside `step`.
`success` and `failure` are predicates on the state, checked every step and
absorbing: once `done`, `step` leaves the physics untouched. `auto_reset` wraps
a task's `step` so finished environments restart (with fresh randomness) and
episode statistics accumulate.

Geometry that differs between configurations (a resized charger, a capped
socket, an object variant switched off) or episodes (hidden variation: a shorter charger
body, a narrower box, a steeper drawer) is a per-environment copy of the model fields
`MODEL_FIELDS` carried in `state.info`; `env_model` substitutes it into the shared MJX
model (the C engine writes it into its thread's MjModel), so every configuration runs in
one batch with one compile.

Contact groups (contype / conaffinity bits, `robot.BIT_*`): the table touches object
bodies; fixtures (the strip, the cabinet) touch bodies and bases; finger pads touch
bodies only; bodies touch bodies and bases; bases never touch bases or the table;
arm links touch nothing.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from vinejax.envs import engine as engines
from vinejax.envs import robot
from vinejax.types import pytree_dataclass, static_field

# The closed set of skills. An edge of a plan is (verb, object, target): "grasp x",
# "insert x in socket k", "pick x", "place x on the table", "push x", "put x in the
# drawer (at spot k)", "close the drawer". Tasks say where each skill's motion goes
# (`operator_scene`); vinejax.data.operators turns it into joint targets.
VERBS = ("grasp", "insert", "pick", "place", "push", "put", "close")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    ctrl_dt: float = 0.05  # 20 Hz control
    sim_dt: float = 0.005  # grasps held in float32 MJX at 5 ms (Newton, pyramidal cones)
    solver_iterations: int = 5
    ls_iterations: int = 8
    max_contact_points: int = 48  # per condim group: bounds constraint rows
    # per collision function, keep only the nearest pairs by bounding sphere (-1: all). Off:
    # with it on, the pad-handle pair lost the ranking to nearer object-wall pairs and the
    # gripper passed through the drawer handle (MJX diverged from MuJoCo C); it saved ~3%.
    max_geom_pairs: int = -1
    max_speed: float = 40.0  # |qvel| beyond this (rad/s or m/s) means the state diverged

    @property
    def substeps(self) -> int:
        n = round(self.ctrl_dt / self.sim_dt)
        if abs(n * self.sim_dt - self.ctrl_dt) > 1e-9:
            raise ValueError(f"ctrl_dt={self.ctrl_dt} is not a multiple of sim_dt={self.sim_dt}")
        return n


@pytree_dataclass
class EnvParams:
    """Everything `reset` and `step` need besides the state: model + configuration table."""

    model: mjx.Model
    configs: dict  # arrays with a leading [n_configs] axis, indexed by config id
    config_names: tuple[str, ...] = static_field()
    sim: SimConfig = static_field()
    max_steps: int = static_field()
    # None: MJX inside the jitted program; a CEngine: MuJoCo C on host threads
    c_engine: engines.CEngine | None = static_field(default=None)
    # hidden per-episode variation: name -> float32[2] (lo, hi) of a uniform draw at reset
    hidden: dict = dataclasses.field(default_factory=dict)

    @property
    def engine(self) -> str:
        return engines.MJX if self.c_engine is None else engines.C


@pytree_dataclass
class EnvState:
    data: mjx.Data | engines.KinematicData  # by engine; the task code reads the same fields
    obs: jax.Array  # [obs_dim] float32
    step: jax.Array  # int32[]: control steps since reset
    success: jax.Array  # bool[]
    failure: jax.Array  # bool[]
    done: jax.Array  # bool[]: success | failure
    info: dict  # per-episode record: config id, geometry, initial poses, counters


@pytree_dataclass
class EpisodeStats:
    episodes: jax.Array  # int32[]: finished episodes
    successes: jax.Array  # int32[]
    failures: jax.Array  # int32[]
    length_sum: jax.Array  # int32[]: control steps over finished episodes

    @staticmethod
    def zeros() -> EpisodeStats:
        z = jnp.zeros((), jnp.int32)
        return EpisodeStats(z, z, z, z)


# ----------------------------------------------------------------------------- scene


def scene_mjcf(
    name: str,
    bodies: str,
    assets: str = "",
    sim: SimConfig = SimConfig(),
    camera_xml: str = "",
) -> str:
    """A full MJCF scene: options, table plane, the arm, and the task's bodies."""
    table = robot.BIT_TABLE
    table_affinity = robot.BIT_BODY  # bases and necks pass below the table surface
    return f"""
<mujoco model="{name}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{sim.sim_dt}" iterations="{sim.solver_iterations}"
          ls_iterations="{sim.ls_iterations}" cone="pyramidal" impratio="1" solver="Newton">
    <flag warmstart="enable"/>
  </option>
  <custom>
    <numeric name="max_contact_points" data="{sim.max_contact_points}"/>
    <numeric name="max_geom_pairs" data="{sim.max_geom_pairs}"/>
  </custom>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <!-- stiffer impedance than the default 0.9 / 0.95 cuts grasp creep ~3x (to under
         1 mm/s); 0.98 / 0.995 creeps less but blew up fast pushes of light boxes -->
    <geom condim="3" solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".55 .5 .45" rgb2=".5 .45 .4" width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
    <material name="arm_dark" rgba=".15 .15 .17 1"/>
    <material name="arm_light" rgba=".75 .75 .78 1"/>
    <material name="pad" rgba=".05 .05 .05 1"/>
    {assets}
  </asset>
  <worldbody>
    <light pos="0.4 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="1 1 0.05" material="table" friction="0.8 0.005 0.0001"
          contype="{table}" conaffinity="{table_affinity}"/>
    {camera_xml}
    {robot.arm_mjcf()}
    {bodies}
  </worldbody>
  <actuator>
    {robot.arm_actuators_mjcf()}
  </actuator>
</mujoco>
"""


def compile_model(xml: str) -> tuple[mujoco.MjModel, mjx.Model]:
    mj = mujoco.MjModel.from_xml_string(xml)
    return mj, mjx.put_model(mj)


def make_engine(mj: mujoco.MjModel, engine: str, threads: int | None = None):
    """The `c_engine` field of EnvParams for an engine name (None for MJX)."""
    engines.check_engine(engine)
    return engines.CEngine(mj, threads) if engine == engines.C else None


def contact_slots(mj: mujoco.MjModel) -> int:
    """Contact slots MJX allocates for this model (drives step and compile time)."""
    return int(mjx.make_data(mj)._impl.contact.dist.shape[0])


# ----------------------------------------------------------------------------- stepping


# Model fields a configuration may set per environment (carried in EnvState.info). A
# geom_margin of -1 switches a geom's contacts off: MJX and MuJoCo C keep a contact only
# where its distance is below the margin.
MODEL_FIELDS = ("geom_size", "geom_pos", "geom_margin", "body_quat")


def model_fields(info: dict) -> dict:
    return {k: info[k] for k in MODEL_FIELDS if k in info}


def env_model(model: mjx.Model, info: dict) -> mjx.Model:
    """The shared MJX model with this environment's model fields substituted."""
    return model.tree_replace(model_fields(info))


def make_data(params: EnvParams, qpos: jax.Array, ctrl: jax.Array):
    """A fresh data record of the params' engine with this qpos and ctrl (velocities zero)."""
    if params.c_engine is not None:
        return params.c_engine.make_data(qpos, ctrl)
    return mjx.make_data(params.model).replace(qpos=qpos, ctrl=ctrl)


def forward(params: EnvParams, data, info: dict):
    """Kinematics (and for MJX the whole forward pass) of a constructed state."""
    if params.c_engine is not None:
        return params.c_engine.advance(data, model_fields(info), 0)[0]
    return mjx.forward(env_model(params.model, info), data)


def physics(
    params: EnvParams, data, info: dict, ctrl: jax.Array, frozen=False
) -> tuple[object, jax.Array]:
    """Holds ctrl for one control period (`substeps` physics steps).

    frozen: a finished episode, whose result the caller discards (the C engine skips it).
    Returns (data, unstable bool[]: the engine gave up on the state, see engine.py)."""
    data = data.replace(ctrl=ctrl)
    if params.c_engine is not None:
        return params.c_engine.advance(data, model_fields(info), params.sim.substeps, frozen)
    model = env_model(params.model, info)
    data = jax.lax.fori_loop(0, params.sim.substeps, lambda _, d: mjx.step(model, d), data)
    return data, jnp.zeros((), bool)


# Failure causes every task has, after its own (`Task.failure_causes`): the episode's time limit
# (which scales with its plan, see collect.rollout) ran out, or the physics diverged.
COMMON_CAUSES = ("timeout", "diverged")


def failure_causes(task) -> tuple[str, ...]:
    """Names of a task's (`vinejax.envs.task.Task`) failure causes, in the order of
    `Outcome.failure_cause` columns and the index `Outcome.cause` takes."""
    return tuple(task.failure_causes) + COMMON_CAUSES


def episode_info(params: EnvParams) -> dict:
    """The fields of EnvState.info that `advance` keeps; every task's reset starts with them.

    step_limit: control steps the episode may take (at most params.max_steps; rollouts set
    it from the plan); cause: index into `failure_causes` of what ended the episode as a
    failure (-1: none yet); diverged: the last step's physics diverged."""
    return {
        "step_limit": jnp.asarray(params.max_steps, jnp.int32),
        "cause": jnp.asarray(-1, jnp.int32),
        "diverged": jnp.zeros((), bool),
    }


def first_cause(task_flags: jax.Array, timeout: jax.Array, bad: jax.Array) -> jax.Array:
    """One exclusive cause per failure: divergence first (the task's predicates then ran
    on the last good state), then the task's causes in their order, then the time limit."""
    n = task_flags.shape[-1]
    task_cause = jnp.where(jnp.any(task_flags), jnp.argmax(task_flags), -1)
    return jnp.where(bad, n + 1, jnp.where(task_cause >= 0, task_cause, jnp.where(timeout, n, -1)))


def diverged(data: mjx.Data, max_speed: float) -> jax.Array:
    """NaN/inf anywhere in the state, or a speed no real scene reaches."""
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    return ~finite | (jnp.max(jnp.abs(data.qvel)) > max_speed)


def advance(
    params: EnvParams,
    state: EnvState,
    action: jax.Array,
    evaluate,
) -> EnvState:
    """The task-independent body of `step`.

    evaluate(params, data, info) -> (obs, success, failure, info) computes the task's
    observation and predicates (info["failure_cause"]: bool flags, one per task cause). A
    done environment is frozen (absorbing); a diverged one is marked failed and its
    physics state kept finite (the last good one) so that nothing downstream sees NaN
    before it is reset. The step that ends an episode in failure records its cause.
    """
    ctrl = robot.action_to_ctrl(action)
    data, unstable = physics(params, state.data, state.info, ctrl, frozen=state.done)
    bad = unstable | diverged(data, params.sim.max_speed)
    data = jax.tree.map(lambda new, old: jnp.where(bad, old, new), data, state.data)
    obs, success, failure, info = evaluate(params, data, state.info)
    step = state.step + 1
    timeout = step >= jnp.minimum(state.info["step_limit"], params.max_steps)
    cause = first_cause(info["failure_cause"], timeout, bad)
    failure = failure | bad | timeout
    success = success & ~failure
    new = EnvState(
        data=data,
        obs=obs,
        step=step,
        success=success,
        failure=failure,
        done=success | failure,
        info={**info, "diverged": bad, "cause": jnp.where(failure, cause, -1)},
    )
    # absorbing: a finished episode does not move
    return jax.tree.map(lambda old, nxt: jnp.where(state.done, old, nxt), state, new)


def env_params(
    mj,
    mx,
    table: dict,
    config_names,
    sim: SimConfig,
    max_steps: int,
    engine: str,
    threads: int | None,
    hidden_defaults: dict,
    hidden: dict | None,
) -> EnvParams:
    """A task's EnvParams: compiled scene (MjModel mj, mjx.Model mx), configuration table
    (numpy arrays with a leading [n_configs] axis), engine and hidden-variation ranges."""
    return EnvParams(
        model=mx,
        configs=jax.tree.map(jnp.asarray, table),
        config_names=tuple(config_names),
        sim=sim,
        max_steps=max_steps,
        c_engine=make_engine(mj, engine, threads),
        hidden=hidden_ranges(hidden_defaults, hidden),
    )


def hidden_ranges(defaults: dict, hidden: dict | None) -> dict:
    """EnvParams.hidden from a task's default ranges and overrides {name: (lo, hi)} (a
    range of one value fixes it); ValueError names an unknown variable or a bad range."""
    ranges = dict(defaults)
    for name, bounds in (hidden or {}).items():
        if name not in defaults:
            raise ValueError(f"unknown hidden variable {name!r}; known: {', '.join(defaults)}")
        lo, hi = (float(b) for b in bounds)
        if not lo <= hi:
            raise ValueError(f"hidden variable {name!r}: range ({lo}, {hi}) has lo > hi")
        ranges[name] = (lo, hi)
    return {name: jnp.array(bounds, jnp.float32) for name, bounds in ranges.items()}


def draw_hidden(params: EnvParams, key: jax.Array) -> dict:
    """One episode's hidden variation: each variable uniform over its range in params."""
    names = sorted(params.hidden)  # the order jit gives a dict, so draws never depend on it
    keys = jax.random.split(key, max(len(names), 1))
    return {
        name: jax.random.uniform(
            k, (), minval=params.hidden[name][0], maxval=params.hidden[name][1]
        )
        for k, name in zip(keys, names)
    }


def home_action() -> jax.Array:
    """The action that holds the arm at its home pose with the gripper open."""
    return jnp.concatenate([jnp.array(robot.HOME_Q), jnp.zeros(1)])


def initial_state(params: EnvParams, qpos: jax.Array, info: dict, evaluate) -> EnvState:
    """The EnvState of a reset: qpos at rest under the home action, evaluated (see
    `advance` for evaluate); info holds `episode_info` and the task's fields."""
    data = forward(params, make_data(params, qpos, robot.action_to_ctrl(home_action())), info)
    obs, _, _, info = evaluate(params, data, info)
    false = jnp.zeros((), bool)
    return EnvState(data, obs, jnp.zeros((), jnp.int32), false, false, false, info)


def auto_reset(reset, step):
    """Wraps a task's (reset, step) into step_auto(params, state, stats, action, key).

    After a step that finishes an episode, the environment is replaced by a fresh
    reset of the same configuration drawn with `key`, and stats count the episode.
    Under vmap the reset is computed for every environment and selected per
    environment, so one diverged or finished environment never touches the others.
    Returns (state, stats, finished: bool[] for the episode that just ended, final
    state of that episode).
    """

    def step_auto(params, state, stats, action, key):
        nxt = step(params, state, action)
        fresh = reset(params, key, nxt.info["config_id"])
        finished = nxt.done
        stats = EpisodeStats(
            episodes=stats.episodes + finished,
            successes=stats.successes + (finished & nxt.success),
            failures=stats.failures + (finished & nxt.failure),
            length_sum=stats.length_sum + jnp.where(finished, nxt.step, 0),
        )
        out = jax.tree.map(lambda f, n: jnp.where(finished, f, n), fresh, nxt)
        return out, stats, finished, nxt

    return step_auto


def config_ids(params: EnvParams, names) -> jax.Array:
    """Config ids for configuration names; unknown names raise listing the valid ones."""
    index = {n: i for i, n in enumerate(params.config_names)}
    unknown = [n for n in names if n not in index]
    if unknown:
        raise ValueError(
            f"unknown configuration {unknown[0]!r}; valid: {', '.join(params.config_names)}"
        )
    return jnp.array([index[n] for n in names], jnp.int32)
