"""A 6-DoF table-top arm with a parallel-jaw gripper: MJCF, forward kinematics, IK.

The arm (waist, shoulder, elbow, forearm roll, wrist pitch, wrist roll) is built
from primitive geoms with link lengths of a ~0.6 m reach table-top arm (close to a
ViperX 300 6-DoF). One table, `ARM`, is the single source of truth: the MJCF and the
JAX forward kinematics are both generated from it, and a test checks that they agree.

Design choices that keep MJX fast and grasps stable in float32 (see DESIGN.md):
- arm links never collide (contype = conaffinity = 0); only the two finger pads do;
- gravity compensation on arm links (as a real arm's controller does), so 20 Hz
  joint-position targets are tracked without sag;
- armature on every joint keeps explicit position servos stable at dt = 5 ms;
- a position-controlled gripper with a force limit (forcerange) squeezes grasped
  objects with a bounded force instead of a stiff, fragile clamp.

Frames: world z is up, the table top is z = 0 and the arm base sits at the origin
facing +x. The tool frame's z axis is the approach direction (out of the palm),
its y axis the finger-opening direction.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from vinejax.envs import spatial


@dataclasses.dataclass(frozen=True)
class ArmJoint:
    name: str
    offset: tuple[float, float, float]  # body origin in the parent body's frame (m)
    axis: tuple[float, float, float]
    range_deg: tuple[float, float]
    kp: float  # position servo stiffness (N m / rad)
    damping: float  # joint damping (N m s / rad)
    armature: float  # reflected rotor inertia (kg m^2)
    link_mass: float  # kg
    link: tuple[float, float, float]  # capsule from the body origin to this point (visual)
    link_radius: float


ARM = (
    ArmJoint(
        "waist",
        (0.0, 0.0, 0.05),
        (0, 0, 1),
        (-170, 170),
        600.0,
        30.0,
        0.15,
        1.0,
        (0, 0, 0.10),
        0.045,
    ),
    ArmJoint(
        "shoulder",
        (0.0, 0.0, 0.10),
        (0, 1, 0),
        (-100, 100),
        900.0,
        40.0,
        0.15,
        1.2,
        (0, 0, 0.28),
        0.035,
    ),
    ArmJoint(
        "elbow", (0.0, 0.0, 0.28), (0, 1, 0), (-110, 95), 600.0, 25.0, 0.10, 0.8, (0.12, 0, 0), 0.03
    ),
    ArmJoint(
        "forearm_roll",
        (0.12, 0.0, 0.0),
        (1, 0, 0),
        (-170, 170),
        150.0,
        5.0,
        0.04,
        0.5,
        (0.14, 0, 0),
        0.028,
    ),
    ArmJoint(
        "wrist_pitch",
        (0.14, 0.0, 0.0),
        (0, 1, 0),
        (-120, 120),
        150.0,
        5.0,
        0.04,
        0.3,
        (0.05, 0, 0),
        0.025,
    ),
    ArmJoint(
        "wrist_roll",
        (0.05, 0.0, 0.0),
        (1, 0, 0),
        (-170, 170),
        80.0,
        3.0,
        0.02,
        0.3,
        (0.04, 0, 0),
        0.03,
    ),
)
N_ARM = len(ARM)
TOOL_OFFSET = (0.125, 0.0, 0.0)  # tool point (between the finger pads) in the wrist_roll frame
# The tool frame: z along wrist_roll +x (approach), y along +y (opening), x = y cross z.
_TOOL_ROT = (
    (0.0, 0.0, 1.0),
    (0.0, 1.0, 0.0),
    (-1.0, 0.0, 0.0),
)  # tool axes (columns) in the wrist frame

FINGER_TRAVEL = 0.036  # each finger slides 0 (closed) .. 0.036 m from the centre line
FINGER_KP = 1000.0  # N/m: 20 mm squeeze error saturates at the force limit
FINGER_FORCE = 20.0  # N, per finger
PAD_HALF = (0.010, 0.004, 0.012)  # finger pad box half sizes in the tool frame (x, y, z)
PAD_FRICTION = 1.5
HOME_Q = (0.0, 0.191, -0.189, 0.0, 1.644, 0.0)  # tool at (0.30, 0, 0.25) pointing down (rad)

# contype / conaffinity bits shared by all scenes (see envs/base.py for the table)
BIT_TABLE, BIT_FIXTURE, BIT_FINGER, BIT_BODY, BIT_BASE = 1, 2, 4, 8, 16


def joint_limits() -> tuple[jax.Array, jax.Array]:
    lo = jnp.array([math.radians(j.range_deg[0]) for j in ARM])
    hi = jnp.array([math.radians(j.range_deg[1]) for j in ARM])
    return lo, hi


def gripper_width(command: jax.Array) -> jax.Array:
    """Finger slide target (m) for a gripper command in [0, 1] (0 open, 1 closed)."""
    return FINGER_TRAVEL * (1.0 - jnp.clip(command, 0.0, 1.0))


# ----------------------------------------------------------------------------- MJCF


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def arm_mjcf(base_pos=(0.0, 0.0, 0.0)) -> str:
    """The arm + gripper as a <body> tree for a worldbody (names prefixed 'arm/')."""
    lines = [f'<body name="arm/base" pos="{_fmt(base_pos)}">']
    lines.append(
        '<geom type="cylinder" size="0.07 0.025" pos="0 0 0.025" material="arm_dark" '
        'contype="0" conaffinity="0" mass="2"/>'
    )
    close = []
    for j in ARM:
        lo, hi = j.range_deg
        lines.append(f'<body name="arm/{j.name}" pos="{_fmt(j.offset)}" gravcomp="1">')
        lines.append(
            f'<joint name="arm/{j.name}" type="hinge" axis="{_fmt(j.axis)}" range="{lo} {hi}" '
            f'damping="{j.damping}" armature="{j.armature}" limited="true"/>'
        )
        lines.append(
            f'<geom type="capsule" fromto="0 0 0 {_fmt(j.link)}" size="{j.link_radius}" '
            f'material="arm_light" contype="0" conaffinity="0" mass="{j.link_mass}"/>'
        )
        close.append("</body>")
    # gripper on the wrist_roll body: palm, two sliding fingers with one box pad each
    tool_quat = "0.7071068 0 0.7071068 0"  # tool z along wrist x
    lines.append(
        f'<site name="arm/tool" pos="{_fmt(TOOL_OFFSET)}" quat="{tool_quat}" size="0.005"/>'
    )
    lines.append(
        '<geom type="box" size="0.02 0.045 0.012" pos="0.07 0 0" material="arm_dark" '
        'contype="0" conaffinity="0" mass="0.3"/>'
    )
    px, py, pz = PAD_HALF
    for side, sign in (("left", 1), ("right", -1)):
        lines.append(
            f'<body name="arm/finger_{side}" pos="{_fmt(TOOL_OFFSET)}" quat="{tool_quat}">'
        )
        lines.append(
            f'<joint name="arm/finger_{side}" type="slide" axis="0 {sign} 0" range="0 {FINGER_TRAVEL}" '
            f'damping="20" armature="0.1" limited="true"/>'
        )
        lines.append(
            f'<geom name="arm/pad_{side}" type="box" size="{px} {py} {pz}" pos="0 {sign * py} 0" '
            f'material="pad" friction="{PAD_FRICTION} 0.01 0.001" mass="0.05" '
            f'contype="{BIT_FINGER}" conaffinity="0" condim="3"/>'
        )
        lines.append(
            f'<geom type="box" size="0.006 0.004 0.03" pos="0 {sign * (2 * py + 0.004)} -0.035" '
            f'material="arm_dark" contype="0" conaffinity="0" mass="0.05"/>'
        )
        lines.append("</body>")
    lines.extend(close)
    lines.append("</body>")
    return "\n".join(lines)


def arm_actuators_mjcf() -> str:
    lines = []
    for j in ARM:
        lo, hi = j.range_deg
        lines.append(
            f'<position name="arm/{j.name}" joint="arm/{j.name}" kp="{j.kp}" '
            f'ctrlrange="{math.radians(lo):.6f} {math.radians(hi):.6f}" ctrllimited="true"/>'
        )
    for side in ("left", "right"):
        lines.append(
            f'<position name="arm/finger_{side}" joint="arm/finger_{side}" kp="{FINGER_KP}" '
            f'ctrlrange="0 {FINGER_TRAVEL}" ctrllimited="true" '
            f'forcerange="{-FINGER_FORCE} {FINGER_FORCE}" forcelimited="true"/>'
        )
    return "\n".join(lines)


def action_to_ctrl(action: jax.Array) -> jax.Array:
    """[7] action (6 joint targets in rad, gripper command in [0, 1]) -> [8] actuator ctrl."""
    lo, hi = joint_limits()
    q = jnp.clip(action[:N_ARM], lo, hi)
    w = gripper_width(action[N_ARM])
    return jnp.concatenate([q, jnp.stack([w, w])])


# ----------------------------------------------------------------------------- kinematics


def _axis_rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues: rotation matrix about a unit axis."""
    x, y, z = axis
    c, s = jnp.cos(angle), jnp.sin(angle)
    k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return jnp.eye(3) + s * k + (1 - c) * (k @ k)


def joint_frames(q: jax.Array, base_pos=(0.0, 0.0, 0.0)):
    """World positions [6, 3] and axes [6, 3] of the arm joints, and the tool pose.

    Returns (joint_pos, joint_axis, tool_pos [3], tool_rot [3, 3]).
    """
    pos = jnp.asarray(base_pos, jnp.float32)
    rot = jnp.eye(3)
    joint_pos, joint_axis = [], []
    for i, j in enumerate(ARM):
        pos = pos + rot @ jnp.asarray(j.offset)
        axis = jnp.asarray(j.axis, jnp.float32)
        joint_pos.append(pos)
        joint_axis.append(rot @ axis)
        rot = rot @ _axis_rotation(axis, q[i])
    tool_pos = pos + rot @ jnp.asarray(TOOL_OFFSET)
    tool_rot = rot @ jnp.asarray(_TOOL_ROT)
    return jnp.stack(joint_pos), jnp.stack(joint_axis), tool_pos, tool_rot


def forward_kinematics(q: jax.Array, base_pos=(0.0, 0.0, 0.0)) -> tuple[jax.Array, jax.Array]:
    """Tool pose (pos [3], rot [3, 3]) in the world for arm joint angles q [6]."""
    _, _, p, r = joint_frames(q, base_pos)
    return p, r


@dataclasses.dataclass(frozen=True)
class ArmAddresses:
    """Where the arm sits in a compiled scene (Python ints)."""

    arm_qpos: tuple[int, ...]  # the N_ARM joints
    arm_qvel: tuple[int, ...]
    finger_qpos: tuple[int, int]  # left, right finger slides
    tool_site: int


def arm_addresses(mj) -> ArmAddresses:
    """The arm's qpos / qvel addresses and tool site in MjModel mj (from `arm_mjcf`)."""
    joint = lambda name: mj.joint(f"arm/{name}").id
    return ArmAddresses(
        arm_qpos=tuple(int(mj.jnt_qposadr[joint(j.name)]) for j in ARM),
        arm_qvel=tuple(int(mj.jnt_dofadr[joint(j.name)]) for j in ARM),
        finger_qpos=tuple(int(mj.jnt_qposadr[joint(f"finger_{s}")]) for s in ("left", "right")),
        tool_site=mj.site("arm/tool").id,
    )


PROPRIO_DIM = 2 * N_ARM + 2  # every observation starts with joint angles, speeds, fingers


def proprio(data, arm: ArmAddresses) -> jax.Array:
    """float32[PROPRIO_DIM]: arm joint angles, joint speeds, finger slides."""
    return jnp.concatenate(
        [
            data.qpos[jnp.array(arm.arm_qpos)],
            data.qvel[jnp.array(arm.arm_qvel)],
            data.qpos[jnp.array(arm.finger_qpos)],
        ]
    )


def unpack_proprio(obs: jax.Array) -> dict:
    """arm_q [..., 6], arm_qd [..., 6], fingers [..., 2] (each pad's slide, 0 = closed)."""
    return {
        "arm_q": obs[..., :N_ARM],
        "arm_qd": obs[..., N_ARM : 2 * N_ARM],
        "fingers": obs[..., 2 * N_ARM : PROPRIO_DIM],
    }


def wrist_roll(xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """Wrist roll (rad, in (-pi, pi]) of a top-down tool at yaw over table point xy.

    For a downward tool the wrist roll axis is the approach axis, so roll = pi + waist
    - yaw on the arm's elbow-up branch, and the waist points at the target.
    """
    return spatial.wrap_angle(jnp.pi + jnp.arctan2(xy[..., 1], xy[..., 0]) - yaw)


def neutral_yaw(xy: jax.Array, yaws: jax.Array) -> jax.Array:
    """Of candidate tool yaws [n] over table point xy, the one with the wrist nearest neutral."""
    return yaws[jnp.argmin(jnp.abs(wrist_roll(xy, yaws)))]


def tool_position(obs: jax.Array) -> jax.Array:
    """[..., 3] tool point of observations [..., D] whose first N_ARM entries are the arm's
    joint positions (every task's observation starts so)."""
    fk = lambda q: forward_kinematics(q)[0]
    return jnp.vectorize(fk, signature="(n)->(k)")(obs[..., :N_ARM])


def top_down_rotation(yaw: jax.Array) -> jax.Array:
    """Tool rotation pointing straight down with the fingers opening along yaw + 90 deg.

    yaw is the heading of the tool x axis; a grasp at yaw closes across the object's
    local x axis when the object has the same yaw.
    """
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x = jnp.stack([c, s, 0.0 * c])
    z = jnp.array([0.0, 0.0, -1.0])
    y = jnp.cross(z, x)
    return jnp.stack([x, y, z], axis=1)


def rotation_error(rot: jax.Array, target: jax.Array) -> jax.Array:
    """World-frame rotation vector taking rot to target (exact log map, |angle| < pi)."""
    r = target @ rot.T
    cos = jnp.clip((jnp.trace(r) - 1) / 2, -1.0, 1.0)
    angle = jnp.arccos(cos)
    vec = jnp.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin = jnp.sin(angle)
    scale = jnp.where(sin > 1e-6, angle / (2 * jnp.maximum(sin, 1e-6)), 0.5)
    return scale * vec


@dataclasses.dataclass(frozen=True)
class IKConfig:
    iterations: int = 40
    damping: float = 0.02  # lambda of damped least squares (m-equivalent)
    rot_weight: float = 0.2  # metres of error per radian: balances position vs orientation
    max_step: float = 0.3  # rad per iteration, keeps DLS steps inside its linear region


def inverse_kinematics(
    target_pos: jax.Array, target_rot: jax.Array, q0: jax.Array, cfg: IKConfig = IKConfig()
) -> tuple[jax.Array, jax.Array]:
    """Damped-least-squares IK from initial joints q0 [6].

    dq = J^T (J J^T + lambda^2 I)^-1 e with the geometric Jacobian and a weighted
    6D error; joint limits by clipping. Returns (q [6], residual [2]: position m, angle rad).
    """
    lo, hi = joint_limits()
    w = jnp.array([1.0, 1.0, 1.0, cfg.rot_weight, cfg.rot_weight, cfg.rot_weight])

    def error(q):
        jp, ja, p, r = joint_frames(q)
        e = jnp.concatenate([target_pos - p, rotation_error(r, target_rot)])
        jac = jnp.concatenate([jnp.cross(ja, p - jp).T, ja.T])  # [6, 6]
        return e, jac

    def body(_, q):
        e, jac = error(q)
        jw = jac * w[:, None]
        dq = jw.T @ jnp.linalg.solve(jw @ jw.T + cfg.damping**2 * jnp.eye(6), e * w)
        dq = jnp.clip(dq, -cfg.max_step, cfg.max_step)
        return jnp.clip(q + dq, lo, hi)

    q = jax.lax.fori_loop(0, cfg.iterations, body, jnp.asarray(q0, jnp.float32))
    e, _ = error(q)
    return q, jnp.stack([jnp.linalg.norm(e[:3]), jnp.linalg.norm(e[3:])])


def ik_seeds() -> jax.Array:
    """Fixed restart configurations spanning waist headings and wrist rolls (elbow up)."""
    return jnp.array(
        [[w, 0.4, -0.2, 0.0, 1.0, r] for w in (-2.4, -1.2, 0.0, 1.2, 2.4) for r in (-1.5, 1.5)]
    )


def solve_ik(
    target_pos: jax.Array, target_rot: jax.Array, cfg: IKConfig = IKConfig(iterations=100)
) -> tuple[jax.Array, jax.Array]:
    """Global IK: DLS from every seed of `ik_seeds` in parallel, keep the best.

    DLS from one start can stall at a joint limit for poses far from it; ten spread
    seeds reach every pose of the arm's workspace (see tests). Returns (q, residual).
    """
    qs, res = jax.vmap(lambda q0: inverse_kinematics(target_pos, target_rot, q0, cfg))(ik_seeds())
    best = jnp.argmin(res[:, 0] + cfg.rot_weight * res[:, 1])
    return qs[best], res[best]
