"""A scripted, noisy teleoperator: subgoal sequence -> motion primitives -> joint targets.

Each edge of a plan (verb, object, target) runs a fixed list of phases; a phase
moves the tool from its pose at the phase start (the anchor) to a target pose
along a minimum-jerk path while holding a gripper command, and the joint
targets come from damped-least-squares IK warm-started at the previous command.
Targets are recomputed from the current scene every step, so the operator
reacts to where objects really are (as a human teleoperator would), but the
noise of its profile (grasp offsets, placement error, approach height, timing)
is drawn afresh for every edge (its pace once per episode). Physics decides whether the
plan works.

Everything is a pure function of (profile, operator state, scene view) and runs
jitted and vmapped over episodes. The scene view is a dict of the MuJoCo data
fields the operator reads (`VIEW_FIELDS`), so it drives MJX and MuJoCo C alike.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vinejax.envs import base, robot, spatial
from vinejax.envs.task import OperatorScene
from vinejax.types import pytree_dataclass

VIEW_FIELDS = ("qpos", "xpos", "xmat", "geom_xpos", "site_xpos", "site_xmat")
TOOL_SITE = 0  # the arm's tool site is the only site of every scene

VERBS = base.VERBS
GRASP, INSERT, PICK, PLACE, PUSH, PUT, CLOSE = (VERBS.index(v) for v in VERBS)

# phase kinds: where the tool goes
HOLD, ABOVE_OBJECT, AT_OBJECT, LIFT, ABOVE_SLOT, AT_SLOT, RETREAT, ABOVE_PUSH, AT_PUSH, PUSHED = (
    range(10)
)
OPEN, CLOSED = 0.0, 1.0

_TAKE = (
    (ABOVE_OBJECT, OPEN, 1.6),
    (AT_OBJECT, OPEN, 1.0),
    (HOLD, CLOSED, 0.6),
    (LIFT, CLOSED, 0.8),
)
_SET_DOWN = (
    (ABOVE_SLOT, CLOSED, 1.8),
    (AT_SLOT, CLOSED, 1.2),
    (HOLD, OPEN, 0.5),
    (RETREAT, OPEN, 0.7),
)
_SHOVE = ((ABOVE_PUSH, OPEN, 1.5), (AT_PUSH, OPEN, 1.0), (PUSHED, OPEN, 2.5), (RETREAT, OPEN, 0.7))
# verb -> phases (kind, gripper command, nominal duration s)
PHASES = {
    GRASP: _TAKE,
    INSERT: _SET_DOWN,
    PICK: _TAKE,
    PLACE: _SET_DOWN,
    PUSH: _SHOVE,
    PUT: _SET_DOWN,
    CLOSE: _SHOVE,
}
TAKES = (GRASP, PICK)  # verbs that end holding their object
MAX_PHASES = max(len(p) for p in PHASES.values())
LIFT_HEIGHT = 0.14
RETREAT_HEIGHT = 0.08


def _phase_table():
    kinds = jnp.full((len(VERBS), MAX_PHASES), HOLD, jnp.int32)
    grips = jnp.zeros((len(VERBS), MAX_PHASES))
    durs = jnp.zeros((len(VERBS), MAX_PHASES))
    counts = jnp.zeros(len(VERBS), jnp.int32)
    for verb, phases in PHASES.items():
        for i, (kind, grip, dur) in enumerate(phases):
            kinds, grips, durs = (
                kinds.at[verb, i].set(kind),
                grips.at[verb, i].set(grip),
                durs.at[verb, i].set(dur),
            )
        counts = counts.at[verb].set(len(phases))
    return kinds, grips, durs, counts


@pytree_dataclass
class Profile:
    """How an operator moves: speed and precision (noise drawn once per episode).

    A pytree of scalars, so episodes with different profiles share one compiled rollout.
    """

    slowness: float  # phase durations x this
    timing_jitter: float  # relative, uniform
    grasp_noise: float  # m, uniform offset of the grasp point in xy
    grasp_noise_z: float  # m
    place_noise: float  # m, std of the placement error in xy
    approach_lo: float  # m, range of approach heights
    approach_hi: float


PROFILES = {
    "careful": Profile(1.3, 0.05, 0.0015, 0.002, 0.0004, 0.10, 0.12),
    "nominal": Profile(1.0, 0.10, 0.0025, 0.003, 0.0008, 0.09, 0.12),
    "hasty": Profile(0.75, 0.15, 0.0030, 0.004, 0.0012, 0.09, 0.11),
    "sloppy": Profile(0.9, 0.20, 0.0040, 0.004, 0.0018, 0.09, 0.12),
}
PROFILE_NAMES = tuple(PROFILES)


def profile_batch(profile_ids: jax.Array) -> Profile:
    """Profiles [B] (a Profile of arrays) for int32 profile ids [B] into PROFILE_NAMES."""
    table = jax.tree.map(lambda *xs: jnp.array(xs, jnp.float32), *PROFILES.values())
    return jax.tree.map(lambda a: a[profile_ids], table)


@pytree_dataclass
class OperatorState:
    plan: jax.Array  # [K, 3] int32 (verb, object, target)
    plan_len: jax.Array  # int32[]
    edge: jax.Array  # int32[]: current edge index (== plan_len when finished)
    phase: jax.Array  # int32[]
    t: jax.Array  # float32[]: steps into the phase
    anchor_pos: jax.Array  # [3] commanded tool pose at the phase start
    anchor_yaw: jax.Array  # float32[] (the tool always points down; see robot.wrist_roll)
    q_cmd: jax.Array  # [6] last joint command (IK warm start)
    grip: jax.Array  # float32[] last gripper command
    held_pos: jax.Array  # [3] grasped object origin in the tool frame (measured after the lift)
    held_yaw: jax.Array  # float32[] object yaw minus tool yaw
    grasp_yaw: jax.Array  # float32[] tool yaw for the current grasp (fixed at the grasp's start)
    goal_yaw: jax.Array  # float32[] object yaw to insert at (fixed at the grasp's start)
    grasp_offset: jax.Array  # [3] this edge's noise (`_edge_noise`)
    place_offset: jax.Array  # [2]
    approach: jax.Array  # float32[] approach height
    slowness: jax.Array  # float32[] duration scale (profile x jitter), per episode
    noise_key: jax.Array  # PRNG key the edges' noise is folded from
    profile: Profile


def _edge_noise(key: jax.Array, edge: jax.Array, profile: Profile) -> dict:
    """The placement noise of one edge: a human's error differs from grasp to grasp."""
    kg, kz, kp, ka = jax.random.split(jax.random.fold_in(key, edge), 4)
    return {
        "grasp_offset": jnp.concatenate(
            [
                jax.random.uniform(kg, (2,), minval=-1, maxval=1) * profile.grasp_noise,
                jax.random.uniform(kz, (1,), minval=-1, maxval=1) * profile.grasp_noise_z,
            ]
        ),
        "place_offset": profile.place_noise * jax.random.normal(kp, (2,)),
        "approach": jax.random.uniform(
            ka, (), minval=profile.approach_lo, maxval=profile.approach_hi
        ),
    }


def init(key: jax.Array, profile: Profile, plan: jax.Array, plan_len, view: dict) -> OperatorState:
    """Operator state at the start of an episode (tool pose read from the scene). The pace
    (slowness) is drawn once per episode, the placement noise afresh for every edge."""
    k_noise, ks = jax.random.split(key)
    q = view["qpos"][: robot.N_ARM]  # the arm's joints come first in every scene
    pos, rot = robot.forward_kinematics(q)
    return OperatorState(
        plan=jnp.asarray(plan, jnp.int32),
        plan_len=jnp.asarray(plan_len, jnp.int32),
        edge=jnp.zeros((), jnp.int32),
        phase=jnp.zeros((), jnp.int32),
        t=jnp.zeros(()),
        anchor_pos=pos,
        anchor_yaw=spatial.matrix_yaw(rot),
        q_cmd=q,
        grip=jnp.zeros(()),
        held_pos=jnp.zeros(3),
        held_yaw=jnp.zeros(()),
        grasp_yaw=jnp.zeros(()),
        goal_yaw=jnp.zeros(()),
        **_edge_noise(k_noise, jnp.zeros((), jnp.int32), profile),
        slowness=profile.slowness
        * (1 + profile.timing_jitter * jax.random.uniform(ks, (), minval=-1, maxval=1)),
        noise_key=k_noise,
        profile=profile,
    )


def finished(op: OperatorState) -> jax.Array:
    return op.edge >= op.plan_len


# An episode may take this much longer than its operator's own timing of the plan, plus a
# few seconds to settle, before it times out: so the limit never decides a plan that works.
PLAN_TIME_MARGIN = 1.25
SETTLE_S = 2.0


def step_limit(op: OperatorState, ctrl_dt: float) -> jax.Array:
    """int32[]: control steps this operator's plan may take (its phases at its slowness)."""
    _, _, durs, _ = _phase_table()
    verbs = op.plan[:, 0]
    per_edge = jnp.sum(durs[verbs], axis=1)  # [K] nominal seconds
    seconds = jnp.sum(jnp.where(jnp.arange(op.plan.shape[0]) < op.plan_len, per_edge, 0.0))
    return jnp.ceil((PLAN_TIME_MARGIN * seconds * op.slowness + SETTLE_S) / ctrl_dt).astype(
        jnp.int32
    )


# ----------------------------------------------------------------------------- geometry


def _min_jerk(s: jax.Array) -> jax.Array:
    s = jnp.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _decide_yaws(scene: OperatorScene) -> tuple[jax.Array, jax.Array]:
    """(tool yaw to grasp at, object yaw to set it down at) for a grasp-like edge.

    Decided once at the start of the edge: recomputed every step, a near-tie between
    the two equivalent grasp yaws would flip the target by pi as the object is touched.
    Of the two (the gripper is symmetric), keep the wrist nearest neutral at both ends.
    """
    obj_yaw, goal_yaw = scene.object_yaw, scene.goal_yaw
    turn = spatial.wrap_angle(goal_yaw - obj_yaw)
    cands = obj_yaw + jnp.pi / 2 + jnp.array([0.0, jnp.pi])  # close across the object's x
    cost = jnp.maximum(
        jnp.abs(robot.wrist_roll(scene.object_origin[:2], cands)),
        jnp.abs(robot.wrist_roll(scene.slot[:2], cands + turn)),
    )
    return cands[jnp.argmin(cost)], goal_yaw


def _targets(op: OperatorState, scene: OperatorScene) -> tuple[jax.Array, jax.Array]:
    """Target tool positions [n_kinds, 3] and yaws [n_kinds] for the current edge."""
    slot = scene.slot.at[:2].add(op.place_offset)
    # setting down: keep the measured object-in-tool offset, turn the tool with the object
    set_yaw = op.goal_yaw - op.held_yaw
    set_pos = slot - robot.top_down_rotation(set_yaw) @ op.held_pos + jnp.array([0.0, 0.0, 0.001])
    up = lambda h: jnp.array([0.0, 0.0, h])
    grasp = scene.grasp_point
    pos = jnp.stack(
        [
            op.anchor_pos,  # HOLD
            grasp + op.grasp_offset.at[2].set(0.0) + up(op.approach),  # ABOVE_OBJECT
            grasp + op.grasp_offset,  # AT_OBJECT
            op.anchor_pos + up(LIFT_HEIGHT),  # LIFT
            set_pos + up(op.approach),  # ABOVE_SLOT
            set_pos,  # AT_SLOT
            op.anchor_pos + up(RETREAT_HEIGHT),  # RETREAT
            scene.push_start + up(op.approach),  # ABOVE_PUSH
            scene.push_start,  # AT_PUSH
            scene.push_end,  # PUSHED
        ]
    )
    a, g, i, p = op.anchor_yaw, op.grasp_yaw, set_yaw, scene.push_yaw
    return pos, jnp.stack([a, g, g, a, i, i, a, p, p, p])


def _interpolate(anchor_pos, anchor_yaw, target_pos, target_yaw, s):
    """Tool pose a fraction s along the path: straight in position, monotone in wrist roll.

    Interpolating the wrist roll (not the shortest rotation) keeps the wrist inside its
    joint range: the shortest rotation from roll 160 deg to -160 deg goes through 180.
    """
    pos = anchor_pos + s * (target_pos - anchor_pos)
    roll_a = robot.wrist_roll(anchor_pos[:2], anchor_yaw)
    roll_t = robot.wrist_roll(target_pos[:2], target_yaw)
    roll = roll_a + s * (roll_t - roll_a)
    yaw = jnp.pi + jnp.arctan2(pos[1], pos[0]) - roll
    return pos, yaw


# ----------------------------------------------------------------------------- acting


def act(
    task, op: OperatorState, view: dict, ctrl_dt: float, ik_cfg=robot.IKConfig(iterations=12)
) -> tuple[OperatorState, jax.Array]:
    """One control step: (new operator state, action [7]).

    task: a `vinejax.envs.task.Task`; its `operator_scene(view, verb, obj, target)` says
    where things are (grasp point, object pose, where it must go, push line).
    """
    kinds, grips, durs, counts = _phase_table()
    done = finished(op)
    verb, obj, target = op.plan[jnp.minimum(op.edge, op.plan.shape[0] - 1)]
    kind = jnp.where(done, HOLD, kinds[verb, op.phase])
    grip = jnp.where(done, op.grip, grips[verb, op.phase])
    steps = jnp.maximum(durs[verb, op.phase] * op.slowness / ctrl_dt, 1.0)
    takes = (verb == GRASP) | (verb == PICK)

    scene = task.operator_scene(view, verb, obj, target)
    edge_start = (op.phase == 0) & (op.t == 0) & takes & ~done
    grasp_yaw, goal_yaw = _decide_yaws(scene)
    op = dataclasses.replace(
        op,
        grasp_yaw=jnp.where(edge_start, grasp_yaw, op.grasp_yaw),
        goal_yaw=jnp.where(edge_start, goal_yaw, op.goal_yaw),
    )
    pos_all, yaw_all = _targets(op, scene)
    target_pos, target_yaw = pos_all[kind], yaw_all[kind]
    s = _min_jerk((op.t + 1) / steps)
    pos, yaw = _interpolate(op.anchor_pos, op.anchor_yaw, target_pos, target_yaw, s)
    q, _ = robot.inverse_kinematics(pos, robot.top_down_rotation(yaw), op.q_cmd, ik_cfg)

    # bookkeeping: phase / edge transitions
    phase_over = (op.t + 1 >= steps) & ~done
    last_phase = op.phase + 1 >= counts[verb]
    # after a grasp's lift, remember where the object sits in the hand
    tool_pos = view["site_xpos"][TOOL_SITE]
    tool_rot = view["site_xmat"][TOOL_SITE].reshape(3, 3)
    measure = phase_over & last_phase & takes
    held_pos = jnp.where(measure, tool_rot.T @ (scene.object_origin - tool_pos), op.held_pos)
    held_yaw = jnp.where(
        measure, spatial.wrap_angle(scene.object_yaw - spatial.matrix_yaw(tool_rot)), op.held_yaw
    )

    new_phase = jnp.where(phase_over, jnp.where(last_phase, 0, op.phase + 1), op.phase)
    new_edge = jnp.where(phase_over & last_phase, op.edge + 1, op.edge)
    fresh = _edge_noise(op.noise_key, new_edge, op.profile)
    noise = {k: jnp.where(new_edge != op.edge, v, getattr(op, k)) for k, v in fresh.items()}
    op = dataclasses.replace(
        op,
        **noise,
        edge=new_edge,
        phase=new_phase,
        t=jnp.where(phase_over, 0.0, op.t + 1),
        anchor_pos=jnp.where(phase_over, pos, op.anchor_pos),
        anchor_yaw=jnp.where(phase_over, yaw, op.anchor_yaw),
        q_cmd=q,
        grip=grip,
        held_pos=held_pos,
        held_yaw=held_yaw,
    )
    return op, jnp.concatenate([q, grip[None]])


def view_of(data, info: dict | None = None) -> dict:
    """What the operator reads: fields of mjx.Data or mujoco.MjData (shaped like MJX's)
    and the episode's info (object kinds and geometry)."""
    out = {k: jnp.asarray(getattr(data, k)) for k in VIEW_FIELDS}
    out["xmat"] = out["xmat"].reshape(-1, 9)
    out["site_xmat"] = out["site_xmat"].reshape(-1, 9)
    out["info"] = info or {}
    return out
