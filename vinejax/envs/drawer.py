"""Drawer packing: put the named can in the open top drawer and close it.

A cabinet stands on the table with its top drawer pulled out toward the robot. A
distractor lies in the exposed front of the drawer; the target can (spam: a flat
box; salmon: a short round can) stands on the table. Three strategies can work:
Pick (lift the distractor out onto the table), Push (shove it back, under the
cabinet top) and Leave (put the target in beside it). Which is reliable depends on
the distractor, for physical reasons:

- an open drawer droops: its tray tilts 0.4-1.8 deg down toward the robot (the slide's
  play, drawn per episode), too little to slide a box (tan 1.8 deg = 0.03 << mu) but on
  the steeper trays enough to roll a can lying on its side back to the front wall after
  it is pushed;
- the distractor box is 68-72 mm across (per episode), so the 72 mm gripper clears it
  by at most 2 mm a side (awkward to pick), but it slides where it is pushed;
- the exposed part of the drawer holds one object: left in place, a distractor
  leaves the target resting on it, and an object that rises above the tray walls
  hits the cabinet top when the drawer closes.

Success: the target inside the drawer and the drawer closed. Failure (absorbing): an
object off the table, the drawer blocked (it stands still short of closed with an object
in it protruding into the cabinet front edge, or once the arm has begun to close it), shut
without the target packed, or the time limit.

One compiled model: the target and the distractor are one body each whose geoms
cover every variant (spam box / salmon can; box / lying can / mug / bowl); a
configuration shrinks the geoms it does not use to a 0.1 mm speck and switches
their contacts off (per-environment `geom_size` / `geom_pos` / `geom_margin`, see
envs/base.py), so the batch has 21 degrees of freedom whatever it holds. Cans are capsules (MJX has no
cylinder-box collision); a standing can rests on a thin box foot.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vinejax.envs import base, camera, robot, spatial, task
from vinejax.envs.robot import BIT_BODY, BIT_FINGER, BIT_FIXTURE, BIT_TABLE

NAME = "drawer"
TARGETS = ("spam", "salmon")
DISTRACTORS = ("box", "can", "mug", "bowl")
OBJECTS = ("target", "distractor", "drawer")
CLASSES = ("spam", "salmon", "box", "can", "mug", "bowl", "drawer")

BIT_HANDLE = 32  # the drawer handle: touched by the finger pads only

# drawer tray, in its own frame: x from the front wall into the cabinet, z up from the floor
TRAY_DEPTH, TRAY_HALF_WIDTH, WALL_TOP, WALL = 0.28, 0.09, 0.055, 0.005
FLOOR = 0.01  # floor top
TILT_DEG = 2.5  # nominal droop (the MJCF's); each episode draws its own, see HIDDEN
OPEN = 0.11  # how far the drawer is pulled out (m): its exposed length
CLOSED_TOL = 0.005  # drawer position within this of closed = closed
# the handle in the tray frame: its front face (x), half width (y), centre height (z)
HANDLE_FACE, HANDLE_HALF_WIDTH, HANDLE_Z = -0.024, 0.045, 0.034
# m: pads this close to the handle's face touch it (they approach it slowly: a wider band
# would count a drawer they have not reached yet)
PRESS_GAP = 0.001
IN_DRAWER_HEIGHT = 0.03  # m: an object bottom at most this above the tray floor is in it
CABINET_DEPTH = 0.32
PLATE_GAP = 0.078  # cabinet top plate underside above the tray origin
SPECK = 1e-4  # size of an unused geom

# geometry variants: (kind, half sizes or (radius, half length), centre in the body frame)
SPAM = ("box", (0.026, 0.045, 0.017), (0.0, 0.0, 0.017))
SALMON = ("capsule", (0.027, 0.001), (0.0, 0.0, 0.028))  # 54 mm across, 56 mm tall
SALMON_FOOT = ("box", (0.018, 0.018, 0.002), (0.0, 0.0, 0.002))
# the box is compiled at its widest (contact bounds are fixed at compile time; a reset only
# narrows it, see HIDDEN)
BOX = ("box", (0.036, 0.050, 0.024), (0.0, 0.0, 0.024))  # 68..72 x 100 x 48 mm
CAN = ("capsule", (0.022, 0.038), (0.0, 0.0, 0.022))  # lying, axis along body y: 44 x 120 mm
MUG = ("capsule", (0.025, 0.006), (0.0, 0.0, 0.031))
MUG_FOOT = ("box", (0.016, 0.016, 0.002), (0.0, 0.0, 0.002))
MUG_HANDLE = ("box", (0.006, 0.012, 0.015), (0.0, 0.031, 0.030))
BOWL = ("box", (0.045, 0.045, 0.016), (0.0, 0.0, 0.016))
TARGET_GEOMS = {"spam": ("spam",), "salmon": ("salmon", "salmon_foot")}
DISTRACTOR_GEOMS = {
    "box": ("box",),
    "can": ("can",),
    "mug": ("mug", "mug_foot", "mug_handle"),
    "bowl": ("bowl",),
}
_VARIANTS = {
    "spam": SPAM,
    "salmon": SALMON,
    "salmon_foot": SALMON_FOOT,
    "box": BOX,
    "can": CAN,
    "mug": MUG,
    "mug_foot": MUG_FOOT,
    "mug_handle": MUG_HANDLE,
    "bowl": BOWL,
}
# grasp across the body x axis at this height; half width across the grasp
GRASP = {
    "spam": (0.017, 0.026),
    "salmon": (0.028, 0.027),
    "box": (0.024, 0.032),
    "can": (0.022, 0.022),
    "mug": (0.031, 0.025),
    "bowl": (0.016, 0.045),
}
MASS = (0.18, 0.15)  # target, distractor (kg): one inertia per body for all its variants

# Box-equivalent half extents (object frame) each object is known by: what the observation
# reports and what the operator aims with. Hidden variation (HIDDEN) makes the real box differ.
NOMINAL_HALF = {
    "spam": SPAM[1],
    "salmon": (SALMON[1][0], SALMON[1][0], SALMON[2][2]),
    "box": (0.035, BOX[1][1], BOX[1][2]),
    "can": (CAN[1][0], CAN[1][1] + CAN[1][0], CAN[1][0]),  # lying along its body y
    "mug": (MUG[1][0], MUG[1][0], MUG[2][2]),
    "bowl": BOWL[1],
}

# Hidden per-episode variation, drawn at reset and absent from the observation (which reports
# NOMINAL_HALF and a tray pose phi's 16-bin boxes cannot resolve to a degree). Ranges:
# - box width 68..72 mm against the 72 mm gripper: at best 2 mm to spare a side, so the
#   operator's few-mm grasp error decides a pick (the paper's "awkward" box pick: 0.55);
# - drawer droop 0.4..1.8 deg (slide play): a can pushed back rolls to the front wall again
#   on the steeper trays and stays back on the shallow ones (can push: 0.45);
# - the distractor lies off the tray's centre line by a fraction (-1..1) of its lateral
#   play (LATERAL_PLAY, and never into a wall): with a box far to one side a target fits
#   beside it (Leave: 0.30-0.35), near the middle it does not. A can's play is small: a
#   target put beside a can slides off its rounded end and shoves it along its axis, so
#   with more play Leave would work for cans (0.46 at 23 mm, n=24) where the paper's
#   demonstrations found it never does (0.00-0.05).
HIDDEN = {
    "box_half_width": (0.034, 0.036),
    "tilt_deg": (0.4, 1.8),
    "distractor_shift": (-1.0, 1.0),
}
LATERAL_PLAY = {"box": 0.032, "can": 0.006, "mug": 0.032, "bowl": 0.032}  # m
# the nominal values (the reported box width, the MJCF's droop, a centred distractor): for tests
NOMINAL_HIDDEN = {
    "box_half_width": (0.035, 0.035),
    "tilt_deg": (TILT_DEG, TILT_DEG),
    "distractor_shift": (0.0, 0.0),
}

# nominal half extents [role (target, distractor), kind] along the tray width (y) and depth (x)
_HALF_Y, _HALF_X = (
    jnp.array(
        [
            [NOMINAL_HALF[n][axis] for n in TARGETS] + [0.0] * (len(DISTRACTORS) - len(TARGETS)),
            [NOMINAL_HALF[n][axis] for n in DISTRACTORS],
        ]
    )
    for axis in (1, 0)
)

COLOURS = {
    "spam": (0.20, 0.35, 0.75),
    "salmon": (0.85, 0.55, 0.45),
    "box": (0.85, 0.70, 0.30),
    "can": (0.60, 0.65, 0.70),
    "mug": (0.95, 0.95, 0.95),
    "bowl": (0.55, 0.35, 0.20),
    "box_red": (0.85, 0.15, 0.15),
    "can_green": (0.20, 0.70, 0.30),
    "drawer": (0.55, 0.45, 0.35),
}
TABLE_X, TABLE_Y = (-0.35, 0.80), (-0.60, 0.60)
PLACE_SPOTS = ((0.28, 0.24), (0.28, -0.24))  # table spots for a removed distractor (by side)

_BODY = f'contype="{BIT_BODY}" conaffinity="{BIT_TABLE | BIT_FIXTURE | BIT_FINGER | BIT_BODY}"'
_FIXTURE = f'contype="{BIT_FIXTURE}" conaffinity="{BIT_BODY}"'
_HANDLE = f'contype="{BIT_HANDLE}" conaffinity="{BIT_FINGER}"'


def _f(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _geom(name, kind, size, pos, extra):
    size = size[:2] if kind == "capsule" else size
    quat = ' quat="0.7071068 0.7071068 0 0"' if name.endswith("/can") else ""  # lying: axis along y
    return f'<geom name="{name}" type="{kind}" size="{_f(size)}" pos="{_f(pos)}"{quat} {extra}/>'


def cabinet_mjcf(front_x: float, y: float, floor_z: float) -> str:
    """Cabinet (fixed) and drawer (slide joint, tilted tray) with the tray origin at floor_z."""
    cx = front_x + CABINET_DEPTH / 2
    plate_z = floor_z + PLATE_GAP + 0.005
    parts = [
        f'<geom name="cabinet/top" type="box" size="{CABINET_DEPTH / 2} 0.12 0.005" '
        f'pos="{cx} {y} {plate_z}" material="drawer" {_FIXTURE}/>',
        # the rest of the cabinet is visual: the slide joint holds the drawer
        f'<geom type="box" size="{CABINET_DEPTH / 2} 0.12 {floor_z / 2}" pos="{cx} {y} {floor_z / 2}" '
        'material="drawer" contype="0" conaffinity="0"/>',
        f'<geom type="box" size="0.005 0.12 {(plate_z + 0.005) / 2}" pos="{front_x + CABINET_DEPTH} {y} '
        f'{(plate_z + 0.005) / 2}" material="drawer" contype="0" conaffinity="0"/>',
    ]
    for side in (-1, 1):
        parts.append(
            f'<geom type="box" size="{CABINET_DEPTH / 2} 0.005 {(plate_z + 0.005) / 2}" '
            f'pos="{cx} {y + side * 0.125} {(plate_z + 0.005) / 2}" material="drawer" contype="0" conaffinity="0"/>'
        )
    hw, d = TRAY_HALF_WIDTH, TRAY_DEPTH
    wall_hz = WALL_TOP / 2
    tray = [
        ("floor", (d / 2, hw, FLOOR / 2), (d / 2, 0, FLOOR / 2)),
        ("front", (WALL / 2, hw, wall_hz), (WALL / 2, 0, wall_hz)),
        ("back", (WALL / 2, hw, wall_hz), (d - WALL / 2, 0, wall_hz)),
        ("left", (d / 2, WALL / 2, wall_hz), (d / 2, hw - WALL / 2, wall_hz)),
        ("right", (d / 2, WALL / 2, wall_hz), (d / 2, -hw + WALL / 2, wall_hz)),
    ]
    parts.append(f'<body name="drawer" pos="{front_x} {y} {floor_z}">')
    parts.append(
        '<joint name="drawer" type="slide" axis="-1 0 0" range="0 0.17" damping="10" frictionloss="12"/>'
    )
    parts.append('<inertial pos="0.14 0 0.03" mass="0.6" diaginertia="0.004 0.005 0.008"/>')
    parts.append(f'<body name="drawer/tray" euler="0 {-TILT_DEG} 0">')
    for name, half, pos in tray:
        parts.append(
            f'<geom name="drawer/{name}" type="box" size="{_f(half)}" pos="{_f(pos)}" material="drawer" '
            f'friction="0.8 0.005 0.0001" {_FIXTURE}/>'
        )
    parts.append(
        f'<geom name="drawer/handle" type="box" size="{-HANDLE_FACE / 2} {HANDLE_HALF_WIDTH} 0.008" '
        f'pos="{HANDLE_FACE / 2} 0 {HANDLE_Z}" '
        f'material="drawer" {_HANDLE}/>'
    )
    parts.append("</body></body>")
    return "\n".join(parts)


def objects_mjcf() -> str:
    parts = []
    for body, geoms, mass in (
        ("target", TARGET_GEOMS, MASS[0]),
        ("distractor", DISTRACTOR_GEOMS, MASS[1]),
    ):
        parts.append(f'<body name="{body}" pos="0 0 0.1">')
        parts.append(f'<freejoint name="{body}"/>')
        # one inertia for every variant: a 6 cm solid of this mass
        i = mass * 0.06**2 / 6
        parts.append(f'<inertial pos="0 0 0.02" mass="{mass}" diaginertia="{i} {i} {i}"/>')
        for group in geoms.values():
            for name in group:
                kind, size, pos = _VARIANTS[name]
                parts.append(
                    _geom(
                        f"{body}/{name}",
                        kind,
                        size,
                        pos,
                        f'material="{name.split("_")[0]}" friction="1 0.005 0.0001" {_BODY}',
                    )
                )
        parts.append("</body>")
    return "\n".join(parts)


def assets_mjcf() -> str:
    return "\n".join(
        f'<material name="{n}" rgba="{_f(c)} 1"/>' for n, c in COLOURS.items() if "_" not in n
    )


# ----------------------------------------------------------------------------- configurations


CABINET_X, CABINET_Y = 0.52, 0.0  # the closed drawer's front face
DRAWER_Z = 0.10  # tray origin height: a top drawer


def _placements():
    """Distractor (x along the exposed tray from its front wall, y, yaw), target (x, y, yaw)."""
    return {
        "A": ((0.066, 0.000, 0.0), (0.30, -0.22, 0.0)),
        "B": ((0.066, -0.010, 0.04), (0.32, -0.18, 0.3)),
        "C": ((0.066, 0.004, -0.04), (0.30, 0.20, -0.2)),
    }


@dataclasses.dataclass(frozen=True)
class Config:
    """One drawer configuration: which target and distractor, and where."""

    name: str  # "seen/A/box/spam", "unseen/bowl", ...
    seen: bool
    placement: tuple  # distractor (x along the exposed tray, y, yaw), target (x, y, yaw)
    target: str  # of TARGETS
    distractor: str  # of DISTRACTORS
    colour: tuple[float, float, float]  # the distractor's


def config_table() -> tuple[Config, ...]:
    out = []
    pl = _placements()
    for place in ("A", "B", "C"):
        for distractor in ("box", "can"):
            for target in TARGETS:
                out.append(
                    Config(
                        name=f"seen/{place}/{distractor}/{target}",
                        seen=True,
                        placement=pl[place],
                        target=target,
                        distractor=distractor,
                        colour=COLOURS[distractor],
                    )
                )
    for name, distractor, colour in (
        ("unseen/box_red", "box", COLOURS["box_red"]),
        ("unseen/can_green", "can", COLOURS["can_green"]),
        ("unseen/bowl", "bowl", COLOURS["bowl"]),
        ("unseen/mug", "mug", COLOURS["mug"]),
    ):
        out.append(Config(name, False, pl["A"], "spam", distractor, colour))
    return tuple(out)


CONFIG_NAMES = tuple(c.name for c in config_table())
SEEN = tuple(n for n in CONFIG_NAMES if n.startswith("seen/"))
UNSEEN = tuple(n for n in CONFIG_NAMES if n.startswith("unseen/"))


def scene_xml(sim: base.SimConfig = base.SimConfig()) -> str:
    bodies = cabinet_mjcf(CABINET_X, CABINET_Y, DRAWER_Z) + objects_mjcf()
    return base.scene_mjcf(
        "drawer", bodies, assets_mjcf(), sim, camera.mjcf(camera.default_camera())
    )


class Layout:
    def __init__(self, mj):
        self.target_body = mj.body("target").id
        self.distractor_body = mj.body("distractor").id
        self.object_body = (self.target_body, self.distractor_body)
        self.object_qpos = tuple(
            int(mj.jnt_qposadr[mj.joint(n).id]) for n in ("target", "distractor")
        )
        self.object_qvel = tuple(
            int(mj.jnt_dofadr[mj.joint(n).id]) for n in ("target", "distractor")
        )
        self.drawer_qpos = int(mj.jnt_qposadr[mj.joint("drawer").id])
        self.drawer_qvel = int(mj.jnt_dofadr[mj.joint("drawer").id])
        self.drawer_body = mj.body("drawer").id
        self.tray_body = mj.body("drawer/tray").id
        arm = robot.arm_addresses(mj)
        self.arm_qpos, self.arm_qvel, self.finger_qpos = arm.arm_qpos, arm.arm_qvel, arm.finger_qpos
        self.tool_site = arm.tool_site
        self.variant_geom = {
            ("target", n): mj.geom(f"target/{n}").id for g in TARGET_GEOMS.values() for n in g
        } | {
            ("distractor", n): mj.geom(f"distractor/{n}").id
            for g in DISTRACTOR_GEOMS.values()
            for n in g
        }
        self.cabinet_top = mj.geom("cabinet/top").id
        self.box_geom = mj.geom("distractor/box").id


@functools.cache
def layout() -> Layout:
    return Layout(mujoco.MjModel.from_xml_string(scene_xml()))


def make_model(sim: base.SimConfig = base.SimConfig()):
    mj, mx = base.compile_model(scene_xml(sim))
    return mj, mx, Layout(mj)


def _variant_geometry(mj, lay, cfg):
    """Per-configuration geom_size / geom_pos / geom_margin: unused variants shrunk to a
    speck at the body centre with their contacts switched off (margin -1)."""
    size = mj.geom_size.astype(np.float32).copy()
    pos = mj.geom_pos.astype(np.float32).copy()
    margin = mj.geom_margin.astype(np.float32).copy()
    used = {("target", n) for n in TARGET_GEOMS[cfg.target]}
    used |= {("distractor", n) for n in DISTRACTOR_GEOMS[cfg.distractor]}
    for key, g in lay.variant_geom.items():
        if key not in used:
            size[g] = SPECK
            pos[g] = (0.0, 0.0, 0.02)
            margin[g] = -1.0
    return size, pos, margin


def make_params(
    sim: base.SimConfig = base.SimConfig(),
    max_steps: int = 900,
    engine: str = "mjx",
    threads: int | None = None,
    hidden: dict | None = None,
) -> base.EnvParams:
    """Model and configuration table; engine `mjx` | `c` (MuJoCo C on `threads` host
    threads); hidden: {name: (lo, hi)} overriding HIDDEN's ranges (equal ends fix one)."""
    mj, mx, lay = make_model(sim)
    configs = config_table()
    sizes, poss, margins = zip(*(_variant_geometry(mj, lay, c) for c in configs))
    table = {
        "target": np.array([TARGETS.index(c.target) for c in configs], np.int32),
        "distractor": np.array([DISTRACTORS.index(c.distractor) for c in configs], np.int32),
        "distractor_pose": np.array([c.placement[0] for c in configs], np.float32),
        "target_pose": np.array([c.placement[1] for c in configs], np.float32),
        "distractor_colour": np.array([c.colour for c in configs], np.float32),
        "seen": np.array([c.seen for c in configs]),
        "geom_size": np.stack(sizes),
        "geom_pos": np.stack(poss),
        "geom_margin": np.stack(margins),
    }
    return base.env_params(
        mj, mx, table, CONFIG_NAMES, sim, max_steps, engine, threads, HIDDEN, hidden
    )


# ----------------------------------------------------------------------------- state


def tray_frame(data) -> tuple[jax.Array, jax.Array]:
    lay = layout()
    return data.xpos[lay.tray_body], data.xmat[lay.tray_body].reshape(3, 3)


def opening(data) -> jax.Array:
    """How far the drawer is out (m); 0 is closed."""
    return data.qpos[layout().drawer_qpos]


def _class_ids(info) -> jax.Array:
    return jnp.stack(
        [info["target_kind"], len(TARGETS) + info["distractor_kind"], jnp.int32(len(CLASSES) - 1)]
    )


def object_half_extents(info) -> jax.Array:
    """[3, 3] box-equivalent half extents of target, distractor, drawer tray."""
    t = jnp.array([NOMINAL_HALF[n] for n in TARGETS], jnp.float32)
    d = jnp.array([NOMINAL_HALF[n] for n in DISTRACTORS], jnp.float32)
    tray = jnp.array([TRAY_DEPTH / 2, TRAY_HALF_WIDTH, WALL_TOP / 2], jnp.float32)
    return jnp.stack([t[info["target_kind"]], d[info["distractor_kind"]], tray])


def observe(params, data, info) -> jax.Array:
    lay = layout()
    pos = jnp.concatenate([data.xpos[jnp.array(lay.object_body)], tray_frame(data)[0][None]])
    quat = jnp.concatenate(
        [data.xquat[jnp.array(lay.object_body)], data.xquat[lay.tray_body][None]]
    )
    colour = jnp.stack(
        [
            jnp.array([COLOURS[t] for t in TARGETS], jnp.float32)[info["target_kind"]],
            info["distractor_colour"],
            jnp.array(COLOURS["drawer"], jnp.float32),
        ]
    )
    classes = jax.nn.one_hot(_class_ids(info), len(CLASSES))
    per_object = jnp.concatenate([pos, quat, object_half_extents(info), colour, classes], axis=1)
    proprio = robot.proprio(data, lay)
    return jnp.concatenate([proprio, per_object.reshape(-1), opening(data)[None]]).astype(
        jnp.float32
    )


PROPRIO_DIM = robot.PROPRIO_DIM
OBJECT_DIM = 3 + 4 + 3 + 3 + len(CLASSES)
OBS_DIM = PROPRIO_DIM + len(OBJECTS) * OBJECT_DIM + 1


def unpack_obs(obs: jax.Array) -> dict:
    """Named views of observations [..., OBS_DIM] (see `observe`); objects in OBJECTS order
    (target, distractor, drawer tray), class ids into CLASSES.

    arm_q, arm_qd [..., 6], fingers [..., 2], pos [..., 3, 3] (target and distractor: bottom
    centre; tray: its front-bottom-centre origin), quat [..., 3, 4], size [..., 3, 3] (box half
    extents), colour [..., 3, 3], class_id [..., 3], present [..., 3], opening [...] (m).
    """
    per = obs[..., PROPRIO_DIM : PROPRIO_DIM + len(OBJECTS) * OBJECT_DIM]
    per = per.reshape(per.shape[:-1] + (len(OBJECTS), OBJECT_DIM))
    return {
        **robot.unpack_proprio(obs),
        "pos": per[..., 0:3],
        "quat": per[..., 3:7],
        "size": per[..., 7:10],
        "colour": per[..., 10:13],
        "class_id": jnp.argmax(per[..., 13 : 13 + len(CLASSES)], axis=-1),
        "present": jnp.ones(per.shape[:-1], bool),
        "opening": obs[..., -1],
    }


FAILURE_CAUSES = ("off_table", "drawer_blocked", "closed_without_target")


def tray_contents(
    tray_pos: jax.Array, tray_rot: jax.Array, points: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(inside the tray's interior footprint, height above the tray floor) of world points
    [..., 3], for the tray origin tray_pos [3] and frame tray_rot [3, 3]."""
    local = (points - tray_pos) @ tray_rot
    inside = (
        (local[..., 0] > WALL)
        & (local[..., 0] < TRAY_DEPTH - WALL)
        & (jnp.abs(local[..., 1]) < TRAY_HALF_WIDTH - WALL)
    )
    return inside, local[..., 2] - FLOOR


def in_drawer(tray_pos: jax.Array, tray_rot: jax.Array, points: jax.Array) -> jax.Array:
    """bool[...]: object bottoms [..., 3] lie in the drawer. The one definition: `evaluate`
    reports it on simulator poses, the scene graph's `in_drawer` relation on observed ones."""
    inside, above_floor = tray_contents(tray_pos, tray_rot, points)
    return inside & (above_floor < IN_DRAWER_HEIGHT)


def in_tray(data, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`tray_contents` in the simulator's tray frame."""
    return tray_contents(*tray_frame(data), points)


def pressing_handle(data) -> jax.Array:
    """bool[]: the tool point is at the handle's face (within PRESS_GAP of touching it, or
    pressing in), inside its width and height, outside the tray: the arm is closing."""
    origin, trot = tray_frame(data)
    tool = (robot.forward_kinematics(data.qpos[: robot.N_ARM])[0] - origin) @ trot
    return (
        (tool[0] > HANDLE_FACE - robot.PAD_HALF[0] - PRESS_GAP)
        & (tool[0] < 0.0)
        & (jnp.abs(tool[1]) < HANDLE_HALF_WIDTH)
        & (jnp.abs(tool[2] - HANDLE_Z) < 0.02)
    )


def evaluate(params, data, info):
    lay = layout()
    pos = data.xpos[jnp.array(lay.object_body)]  # body origins sit at each object's bottom centre
    rot = data.xmat[jnp.array(lay.object_body)].reshape(2, 3, 3)
    inside, above_floor = in_tray(data, pos)
    closed = opening(data) < CLOSED_TOL
    # protruding: an object in the tray whose (box-equivalent) top rises into the cabinet
    # opening and whose far side reaches the cabinet front edge
    origin, trot = tray_frame(data)
    half = object_half_extents(info)[:2]  # [2, 3]
    centre = pos + jnp.einsum("nij,nj->ni", rot, half * jnp.array([0.0, 0.0, 1.0]))
    local_c = (centre - origin) @ trot
    extent = jnp.einsum("nji,ni->nj", jnp.abs(jnp.einsum("ji,njk->nik", trot, rot)), half)
    top = local_c[:, 2] + extent[:, 2] - FLOOR
    far_x = local_c[:, 0] + extent[:, 0]
    protrudes = (
        in_tray(data, centre)[0]
        & (top > PLATE_GAP - FLOOR - 0.002)
        & (far_x > opening(data) - 0.004)
    )
    # blocked: the drawer stands still short of closed with an object protruding, or once
    # the arm has pressed its handle (the close has begun: an object caught on the cabinet
    # that the box-extent test above misses, one leaning or wedged, stops it)
    close_begun = info["close_begun"] | pressing_handle(data)
    rest = jnp.abs(data.qvel[lay.drawer_qvel]) < 0.01
    stuck = (jnp.any(protrudes) | close_begun) & rest & ~closed
    blocked_count = jnp.where(stuck, info["blocked_count"] + 1, 0)
    blocked = blocked_count >= 10
    off_table = (
        (pos[:, 0] < TABLE_X[0])
        | (pos[:, 0] > TABLE_X[1])
        | (pos[:, 1] < TABLE_Y[0])
        | (pos[:, 1] > TABLE_Y[1])
        | (pos[:, 2] < -0.05)
    )
    # packed: the target stands on the tray floor (not propped on the distractor), upright
    target_in = inside[0] & (above_floor[0] < 0.012) & (jnp.abs(rot[0, 2, 2]) > 0.85)
    success = closed & target_in
    # there is no skill to reopen the drawer: shut without the target packed is final
    shut_out = closed & ~target_in
    failure = jnp.any(off_table) | blocked | shut_out
    info = {
        **info,
        "blocked_count": blocked_count,
        "close_begun": close_begun,
        "failure_cause": jnp.stack([jnp.any(off_table), blocked, shut_out]),
        "in_drawer": in_drawer(*tray_frame(data), pos),
    }
    return observe(params, data, info), success, failure, info


def reset(params, key, config_id) -> base.EnvState:
    lay = layout()
    cfg = jax.tree.map(lambda a: a[config_id], params.configs)
    k_d, k_t, k_hidden = jax.random.split(key, 3)
    hidden = base.draw_hidden(params, k_hidden)
    is_box = cfg["distractor"] == DISTRACTORS.index("box")
    box_size = cfg["geom_size"][lay.box_geom]
    geom_size = (
        cfg["geom_size"]
        .at[lay.box_geom, 0]
        .set(jnp.where(is_box, hidden["box_half_width"], box_size[0]))
    )
    tilt = jnp.radians(hidden["tilt_deg"])
    tilt_quat = jnp.array([jnp.cos(-tilt / 2), 0.0, jnp.sin(-tilt / 2), 0.0])
    info = {
        **base.episode_info(params),
        "config_id": jnp.asarray(config_id, jnp.int32),
        "hidden": hidden,
        "body_quat": jnp.asarray(params.model.body_quat).at[lay.tray_body].set(tilt_quat),
        "geom_size": geom_size,
        "geom_pos": cfg["geom_pos"],
        "geom_margin": cfg["geom_margin"],
        "target_kind": cfg["target"],
        "distractor_kind": cfg["distractor"],
        "distractor_colour": cfg["distractor_colour"],
        "blocked_count": jnp.zeros((), jnp.int32),
        "close_begun": jnp.zeros((), bool),
        "failure_cause": jnp.zeros(len(FAILURE_CAUSES), bool),
        "in_drawer": jnp.zeros(2, bool),
    }
    qpos = jnp.asarray(params.model.qpos0)
    qpos = qpos.at[jnp.array(lay.arm_qpos)].set(jnp.array(robot.HOME_Q))
    qpos = qpos.at[jnp.array(lay.finger_qpos)].set(robot.FINGER_TRAVEL)
    qpos = qpos.at[lay.drawer_qpos].set(OPEN)
    d_local = cfg["distractor_pose"] + jax.random.uniform(
        k_d, (3,), minval=-1, maxval=1
    ) * jnp.array([0.004, 0.006, 0.05])
    room = TRAY_HALF_WIDTH - WALL - _HALF_Y[1, cfg["distractor"]] - 0.002  # inside the walls
    play = jnp.array([LATERAL_PLAY[d] for d in DISTRACTORS])[cfg["distractor"]]
    shifted = d_local[1] + hidden["distractor_shift"] * play
    d_local = d_local.at[1].set(jnp.clip(shifted, -room, room))
    # distractor in the open tray: tray frame point -> world
    tray_origin = jnp.array([CABINET_X - OPEN, CABINET_Y, DRAWER_Z])
    tray_rot = jnp.array(
        [
            [jnp.cos(tilt), 0.0, -jnp.sin(tilt)],
            [0.0, 1.0, 0.0],
            [jnp.sin(tilt), 0.0, jnp.cos(tilt)],
        ]
    )
    d_pos = tray_origin + tray_rot @ jnp.array([d_local[0], d_local[1], FLOOR + 0.0005])
    t_pose = cfg["target_pose"] + jax.random.uniform(k_t, (3,), minval=-1, maxval=1) * jnp.array(
        [0.01, 0.01, 0.15]
    )
    adr_t, adr_d = lay.object_qpos
    qpos = qpos.at[adr_t : adr_t + 3].set(jnp.array([t_pose[0], t_pose[1], 0.0005]))
    qpos = qpos.at[adr_t + 3 : adr_t + 7].set(spatial.yaw_quat(t_pose[2]))
    qpos = qpos.at[adr_d : adr_d + 3].set(d_pos)
    d_quat = spatial.quat_mul(tilt_quat, spatial.yaw_quat(d_local[2]))
    qpos = qpos.at[adr_d + 3 : adr_d + 7].set(d_quat)
    return base.initial_state(params, qpos, info, evaluate)


home_action = base.home_action


def step(params, state, action):
    return base.advance(params, state, action, evaluate)


# ----------------------------------------------------------------------------- operator hooks

PUSH_TO = 0.130  # tray-frame x the pusher's pads reach: the distractor's near face ends past the cabinet edge
PUSH_LEAD = 0.020  # m the pusher may run ahead of what it pushes
_GRASP_H = jnp.array(
    [[GRASP[t][0] for t in TARGETS] + [0.0] * 2, [GRASP[d][0] for d in DISTRACTORS]]
)


def beside_spot(distractor_y, distractor_half_y, target_half_y, gap: float = 0.0) -> jax.Array:
    """Tray-frame y of the target's centre set down beside the distractor, on the roomier
    side, `gap` clear of it and inside the walls. Half extents are along the tray's width.
    The operator aims there; segmentation labels a release nearer it than the tray's
    middle as "put beside"."""
    inner = TRAY_HALF_WIDTH - WALL
    room_left = inner - (distractor_y + distractor_half_y)
    room_right = (distractor_y - distractor_half_y) + inner
    side = jnp.where(room_left >= room_right, 1.0, -1.0)
    spot = distractor_y + side * (distractor_half_y + target_half_y + gap)
    return jnp.clip(spot, -inner + target_half_y, inner - target_half_y)


PICK, PLACE, PUSH, PUT, CLOSE = (task.verb_id(v) for v in ("pick", "place", "push", "put", "close"))
T, D, TRAY = range(len(OBJECTS))  # object roles: target, distractor, drawer
PUT_GAP = 0.004  # m the operator aims to leave between a target put beside and the distractor


def _tray(view: dict, lay) -> tuple[jax.Array, jax.Array]:
    return view["xpos"][lay.tray_body], view["xmat"][lay.tray_body].reshape(3, 3)


def _put_slot(view: dict, lay, kinds, spot) -> jax.Array:
    """Where a put sets the target's bottom centre: the exposed middle of the tray (spot 0) or
    beside the distractor, on its roomier side (spot 1)."""
    tray_o, tray_r = _tray(view, lay)
    d_local = (view["xpos"][lay.distractor_body] - tray_o) @ tray_r
    beside = beside_spot(d_local[1], _HALF_Y[1, kinds[1]], _HALF_Y[0, kinds[0]], gap=PUT_GAP)
    y = jnp.where(spot == 1, beside, 0.0)
    return tray_o + tray_r @ jnp.array([(WALL + OPEN) / 2, 0.0, FLOOR]).at[1].set(y)


def _place_slot(view: dict, lay) -> jax.Array:
    """Where a place sets the distractor down: the table spot farther from the target."""
    spots = jnp.array([[x, y, 0.0] for x, y in PLACE_SPOTS])
    t_xy = view["xpos"][lay.target_body, :2]
    return spots[jnp.argmax(jnp.linalg.norm(spots[:, :2] - t_xy, axis=1))]


def _push_line(view: dict, lay, kinds) -> tuple[jax.Array, jax.Array]:
    """(start, end) of the pads pushing the distractor along the tray x from its robot side.

    Compliant pushing: the pads lead what they push by at most PUSH_LEAD, so a blocked
    drawer or object is pressed with a bounded force, not the arm's full stiffness. The end
    is fixed in the world (the nominal open tray), so a drawer dragged along by what is
    pushed is not chased shut.
    """
    tray_o, tray_r = _tray(view, lay)
    pad = robot.PAD_HALF[0]
    push_z = FLOOR + 0.022  # pad bottoms 10 mm above the floor: they push faces, not bottom edges
    d_local = (view["xpos"][lay.distractor_body] - tray_o) @ tray_r
    d_rel_yaw = spatial.matrix_yaw(
        view["xmat"][lay.distractor_body].reshape(3, 3)
    ) - spatial.matrix_yaw(tray_r)
    reach = (
        jnp.abs(jnp.cos(d_rel_yaw)) * _HALF_X[1, kinds[1]]
        + jnp.abs(jnp.sin(d_rel_yaw)) * _HALF_Y[1, kinds[1]]
    )  # the distractor's extent toward the robot
    near_face = d_local[0] - reach
    start = jnp.array([near_face - pad - 0.006, d_local[1], push_z])  # pads clear of the handle
    end = jnp.array([jnp.minimum(PUSH_TO, near_face + PUSH_LEAD) - pad, d_local[1], push_z])
    nominal_tray = jnp.array([CABINET_X - OPEN, CABINET_Y, DRAWER_Z])
    return tray_o + tray_r @ start, nominal_tray + tray_r @ end


def _close_line(view: dict, lay) -> tuple[jax.Array, jax.Array]:
    """(start, end) of the pads pushing the handle until the drawer is shut, leading the
    handle by at most PUSH_LEAD."""
    tray_o, tray_r = _tray(view, lay)
    pad = robot.PAD_HALF[0]
    start = tray_o + tray_r @ jnp.array([HANDLE_FACE - pad - 0.010, 0.0, HANDLE_Z])
    lead = tray_o + tray_r @ jnp.array([HANDLE_FACE + PUSH_LEAD - pad, 0.0, HANDLE_Z])
    shut = jnp.array([CABINET_X + HANDLE_FACE - pad + 0.012, CABINET_Y, DRAWER_Z + HANDLE_Z])
    return start, shut.at[0].set(jnp.minimum(shut[0], lead[0]))


def operator_scene(view: dict, verb, obj, target) -> task.OperatorScene:
    """Where the operator's motions go for an edge on object obj (target, distractor, drawer):
    pick (grasp points per variant), put (`_put_slot`), place (`_place_slot`), push
    (`_push_line`), close (`_close_line`)."""
    lay = layout()
    info = view["info"]
    kinds = jnp.stack([info["target_kind"], info["distractor_kind"]])
    body = jnp.array(lay.object_body + (lay.tray_body,))[obj]
    origin = view["xpos"][body]
    rot = view["xmat"][body].reshape(3, 3)
    obj_yaw = spatial.matrix_yaw(rot)
    tray_yaw = spatial.matrix_yaw(_tray(view, lay)[1])
    role = jnp.minimum(obj, D)
    grasp_point = origin + rot @ jnp.array([0.0, 0.0, _GRASP_H[role, kinds[role]]])
    # the spam box is set down square to the tray; cans keep their yaw
    square_yaw = tray_yaw + jnp.round((obj_yaw - tray_yaw) / jnp.pi) * jnp.pi
    goal_yaw = jnp.where((verb == PICK) & (obj == T) & (kinds[0] == 0), square_yaw, obj_yaw)
    slot = jnp.where(verb == PUT, _put_slot(view, lay, kinds, target), _place_slot(view, lay))
    push, close = _push_line(view, lay, kinds), _close_line(view, lay)
    push_start, push_end = (jnp.where(verb == CLOSE, c, p) for p, c in zip(push, close))
    return task.OperatorScene(
        object_origin=origin,
        object_yaw=obj_yaw,
        grasp_point=grasp_point,
        goal_yaw=goal_yaw,
        slot=slot,
        push_start=push_start,
        push_end=push_end,
        # of the two tool yaws square to the tray, the wrist nearest neutral
        push_yaw=robot.neutral_yaw(push_start[:2], tray_yaw + jnp.array([0.0, jnp.pi])),
    )


# ----------------------------------------------------------------------------- plans

STRATEGIES = ("pick", "push", "leave")  # what to do with the distractor in the drawer


def plan(strategy: str) -> tuple[np.ndarray, int]:
    """Edges of a drawer strategy: pick | push | leave, then put the target in and close."""
    deal = {"pick": [(PICK, D, 0), (PLACE, D, 0)], "push": [(PUSH, D, 0)], "leave": []}
    if strategy not in deal:
        raise ValueError(f"unknown strategy {strategy!r}; known: {', '.join(deal)}")
    beside = 1 if strategy == "leave" else 0  # put target: 0 drawer centre, 1 beside the distractor
    return task.pad_plan(deal[strategy] + [(PICK, T, 0), (PUT, T, beside), (CLOSE, TRAY, 0)])


def paths(config: Config) -> list[tuple[str, tuple[np.ndarray, int]]]:
    """One path per strategy: "box/push"."""
    return [(f"{config.distractor}/{s}", plan(s)) for s in STRATEGIES]


def instructed(config: Config) -> tuple[str, ...]:
    return (config.target,)


# ----------------------------------------------------------------------------- perception


def scene_objects(u: dict) -> dict:
    """Per object (target, distractor, drawer tray) from `unpack_obs`: class [3] (into
    CLASSES), valid, centre [3, 3] (box centre), rot [3, 3, 3], half [3, 3], rgb [3, 3]."""
    rot = spatial.quat_matrix(u["quat"])
    half = u["size"]
    # target and distractor origins are bottom centres; the tray's is its front-bottom centre
    offset = half * jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    return {
        "class": u["class_id"],
        "valid": u["present"],
        "centre": u["pos"] + jnp.einsum("nij,nj->ni", rot, offset),
        "rot": rot,
        "half": half,
        "rgb": u["colour"],
    }


def contents(u: dict) -> jax.Array:
    """bool[2]: target, distractor lie in the drawer (`in_drawer`), from `unpack_obs`."""
    tray_pos, tray_rot = u["pos"][TRAY], spatial.quat_matrix(u["quat"][TRAY])
    return in_drawer(tray_pos, tray_rot, u["pos"][:TRAY]) & u["present"][:TRAY]


def scene_relations(u: dict, objs: dict) -> list:
    """in_drawer (as `evaluate`), blocks (a distractor in the exposed tray: in front of the
    cabinet edge, at tray x = opening), drawer_open / drawer_closed."""
    tray_pos, tray_rot = u["pos"][TRAY], spatial.quat_matrix(u["quat"][TRAY])
    inside = contents(u)
    rel_rot = jnp.einsum("ji,njk->nik", tray_rot, objs["rot"][:TRAY])  # object -> tray frame
    reach_x = jnp.sum(jnp.abs(rel_rot[:, 0, :]) * objs["half"][:TRAY], axis=-1)
    near_face = ((objs["centre"][:TRAY] - tray_pos) @ tray_rot)[:, 0] - reach_x
    distractor = jnp.isin(objs["class"][:TRAY], jnp.array(DISTRACTOR_CLASSES))
    blocks = inside & distractor & (near_face < u["opening"])
    closed = u["opening"] < CLOSED_TOL
    cls = objs["class"]
    none = jnp.full(TRAY, task.NONE)
    return [
        (cls[:TRAY], "in_drawer", none, inside),
        (cls[:TRAY], "blocks", jnp.broadcast_to(cls[TRAY], (TRAY,)), blocks),
        (cls[TRAY:], "drawer_open", none[:1], (~closed & u["present"][TRAY])[None]),
        (cls[TRAY:], "drawer_closed", none[:1], (closed & u["present"][TRAY])[None]),
    ]


def event_labels(obs: jax.Array) -> task.EventLabels:
    """A close event picks the object nearest the tool; an open one puts the target (beside
    the distractor if released nearer `beside_spot` than the tray's middle) or places the
    distractor; a pass records the tool's tray-frame x (`pass_edge`)."""
    u = unpack_obs(obs)
    geo = scene_objects(u)
    tool = robot.tool_position(obs)
    held = task.nearest(tool, geo["centre"][:TRAY], geo["valid"][:TRAY])
    tray_pos, tray_rot = u["pos"][TRAY], spatial.quat_matrix(u["quat"][TRAY])
    local = (u["pos"][:TRAY] - tray_pos) @ tray_rot  # target, distractor in the tray frame
    yaw = spatial.matrix_yaw(spatial.quat_matrix(u["quat"][:TRAY])) - spatial.matrix_yaw(tray_rot)
    half_y = (
        jnp.abs(jnp.cos(yaw)) * u["size"][:TRAY, 1] + jnp.abs(jnp.sin(yaw)) * u["size"][:TRAY, 0]
    )
    beside_y = beside_spot(local[D, 1], half_y[D], half_y[T])
    beside = contents(u)[D] & (jnp.abs(local[T, 1] - beside_y) < jnp.abs(local[T, 1]))
    put = jnp.stack([jnp.int32(PUT), jnp.int32(T), beside.astype(jnp.int32)])
    return task.EventLabels(
        close=jnp.stack([jnp.int32(PICK), held, jnp.int32(0)]),
        open=jnp.where(held == T, put, jnp.array([PLACE, D, 0], jnp.int32)),
        pass_x=((tool - tray_pos) @ tray_rot)[0],
    )


def pass_edge(pass_x: jax.Array) -> jax.Array:
    """A pass that went down inside the tray (x > 0) pushes what is in it; in front, the drawer."""
    push = jnp.array([PUSH, D, 0], jnp.int32)
    close = jnp.array([CLOSE, TRAY, 0], jnp.int32)
    return jnp.where(pass_x > 0.0, push, close)


DISTRACTOR_CLASSES = tuple(CLASSES.index(d) for d in DISTRACTORS)

TASK = task.Task(
    name=NAME,
    objects=OBJECTS,
    classes=CLASSES,
    roles=tuple(T if c in TARGETS else D if c in DISTRACTORS else TRAY for c in CLASSES),
    parts=(),
    graspable=TARGETS + DISTRACTORS,
    # a learned planner may propose any movable object for these (the plans use fewer)
    verbs=(
        ("pick", (T, D)),
        ("place", (T, D)),
        ("push", (T, D)),
        ("put", (T, D)),
        ("close", (TRAY,)),
    ),
    configs=config_table(),
    obs_dim=OBS_DIM,
    failure_causes=FAILURE_CAUSES,
    table_x=TABLE_X,
    table_y=TABLE_Y,
    instruction=("put", task.One(TARGETS, "a target"), "drawer", "close", "drawer"),
    **task.hooks(globals()),
)
