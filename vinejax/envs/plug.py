"""Plug insertion: three chargers into a power strip, where the order decides success.

The physical reason (DESIGN.md, Environments): the rectangular charger is a wide
body (88 mm) on a tall neck. Seated, its body overhangs the neighbouring sockets
at a height above the small and round chargers (whose tops stay 4-6 mm below it).
So it can be seated *last*, sliding over a short neighbour, but seated early it
covers the neighbour socket: a later charger lands on the overhang instead of
entering its socket, and is left resting there (jammed). Sockets are filled
right to left (socket 0 first), so on a 3-socket strip only orders that seat the
rectangular charger last succeed; the same holds for the 2-socket strip.

Geometry, in each object's own frame (metres): a charger's origin is the bottom
centre of its plug (the "base", 18 x 18 x 12 mm), which enters a 24 x 24 x 10 mm
pocket of the strip with 3 mm clearance; its body sits 2 mm above the strip top
when seated.
Bases and necks never touch the table (they pass below its surface while a
charger stands on its body), so a wide charger stands stably on the table and a
narrow plug still has a real pocket to enter.

Configurations (one compiled model for all; per-environment geometry in
`info["geom_size"]` / `info["geom_pos"]`):
- seen: placements A, B, C x {3-socket, 3-socket rotated 180 deg, 2-socket} (9);
- unseen: a novel charger placement, an unseen strip colour, and an unseen charger
  shape: a taller small charger whose top reaches the rectangular overhang, so
  only the order that puts the round charger next to the rectangular one works (3).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from vinejax.envs import base, camera, robot, spatial, task
from vinejax.envs.robot import BIT_BASE, BIT_BODY, BIT_FINGER, BIT_FIXTURE, BIT_TABLE

NAME = "plug"
CHARGERS = ("small", "round", "rectangular")
OBJECTS = CHARGERS + ("strip",)
N_CHARGERS = len(CHARGERS)
MAX_SOCKETS = 3
SOCKET_PITCH = 0.05
POCKET_HALF = 0.012  # 24 mm pocket: 3 mm clearance around the 18 mm plug
POCKET_FLOOR = 0.020  # strip frame z of the pocket floor
STRIP_TOP = 0.030
STRIP_HALF = (0.03, 0.10, 0.015)  # x (depth), y (length), z
BASE_HALF = (0.009, 0.009, 0.006)  # the plug block every charger has
SEAT_XY_TOL = 0.0045  # base centre to pocket centre
SEAT_Z_TOL = 0.003  # base bottom above the pocket floor
TABLE_X = (-0.35, 0.80)  # table extent (the plane is infinite; leaving this is "off the table")
TABLE_Y = (-0.60, 0.60)
PARK = ((-0.25, 0.40), (-0.25, -0.40), (-0.30, 0.0))  # out of reach, per charger
STRIP_SHIFT_TOL, STRIP_YAW_TOL = 0.015, 0.12
REST_STEPS = 10  # 0.5 s at rest off the table and unseated = jammed

# body geometry per charger (charger frame): geom half sizes and centres
SMALL_BODY = ((0.014, 0.014, 0.012), (0.0, 0.0, 0.024))  # 28 x 28 x 24 mm, top at 36 mm
TALL_SMALL_BODY = (
    (0.014, 0.014, 0.024),
    (0.0, 0.0, 0.036),
)  # unseen shape: 48 mm tall, reaches the overhang
ROUND_BODY = ((0.015, 0.001, 0.0), (0.0, 0.0, 0.028))  # capsule r 15 mm, 32 mm tall
RECT_NECK = ((0.009, 0.009, 0.018), (0.0, 0.0, 0.030))  # 36 mm neck on the base
RECT_BODY = ((0.017, 0.044, 0.015), (0.0, 0.0, 0.063))  # 34 x 88 x 30 mm, bottom at 48 mm

# Hidden per-episode variation, drawn at reset and absent from the observation (which
# reports the nominal RECT_BODY): the rectangular charger's body length, 70-88 mm (makes
# of one brick-shaped adapter). Seated early, a body longer than about 74 mm covers the
# neighbour pocket (a later charger is pressed onto it and shoves the strip); a shorter
# one leaves it free, so a rectangular-early order now and then works (2-socket
# rectangular>small, n=16 each: 0.50 at 68 mm, 0.06 at 74 mm, 0 from 80 mm). The MJCF holds
# the longest (contact bounds are fixed at compile time); a reset only shortens it.
HIDDEN = {"rect_half_length": (0.035, 0.044)}
NOMINAL_HIDDEN = {"rect_half_length": (RECT_BODY[0][1],) * 2}  # the MJCF's: for tests

# height of each charger's frame origin below its body bottom (the sunken part)
SUNK = (0.012, 0.012, 0.048)
MASS = (0.06, 0.07, 0.12)
GRASP_Z = (SMALL_BODY[1][2], ROUND_BODY[1][2], RECT_BODY[1][2])  # grasp at body centre

COLOURS = {
    "small": (0.92, 0.92, 0.90),
    "round": (0.25, 0.45, 0.85),
    "rectangular": (0.12, 0.12, 0.12),
    "strip": (0.85, 0.85, 0.80),
    "strip_unseen": (0.80, 0.20, 0.20),
}

# contact classes (see base.py)
_BODY = f'contype="{BIT_BODY}" conaffinity="{BIT_TABLE | BIT_FIXTURE | BIT_FINGER | BIT_BODY | BIT_BASE}"'
_BASE = f'contype="{BIT_BASE}" conaffinity="{BIT_FIXTURE | BIT_BODY}"'
_FIXTURE = f'contype="{BIT_FIXTURE}" conaffinity="{BIT_BODY | BIT_BASE}"'


def socket_y() -> jax.Array:
    """Strip-frame y of sockets 0..MAX_SOCKETS-1 (socket 0 is the rightmost, y < 0); a
    2-socket strip uses sockets 0 and 1."""
    return (jnp.arange(MAX_SOCKETS) - 1) * SOCKET_PITCH


def _f(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _strip_geoms() -> list[tuple[str, tuple, tuple]]:
    """(name, half size, centre) of the strip's boxes: slab, rails, bars between pockets, cap."""
    hx, hy, _ = STRIP_HALF
    wall_h = (STRIP_TOP - POCKET_FLOOR) / 2
    wall_z = POCKET_FLOOR + wall_h
    rail_hx = (hx - POCKET_HALF) / 2
    geoms = [("slab", (hx, hy, POCKET_FLOOR / 2), (0.0, 0.0, POCKET_FLOOR / 2))]
    for side, sign in (("rail_front", 1), ("rail_back", -1)):
        geoms.append((side, (rail_hx, hy, wall_h), (sign * (POCKET_HALF + rail_hx), 0.0, wall_z)))
    edges = (
        [-hy]
        + [y + s * POCKET_HALF for y in (-SOCKET_PITCH, 0.0, SOCKET_PITCH) for s in (-1, 1)]
        + [hy]
    )
    for i in range(0, len(edges), 2):
        lo, hi = edges[i], edges[i + 1]
        geoms.append(
            (f"bar{i // 2}", (POCKET_HALF, (hi - lo) / 2, wall_h), (0.0, (lo + hi) / 2, wall_z))
        )
    geoms.append(("cap", (POCKET_HALF, POCKET_HALF, wall_h), CAP_BURIED))
    return geoms


CAP_BURIED = (0.0, SOCKET_PITCH, -0.5)  # 3-socket strips keep the cap far under the table
CAP_IN_SOCKET2 = (0.0, SOCKET_PITCH, POCKET_FLOOR + (STRIP_TOP - POCKET_FLOOR) / 2)


def bodies_mjcf() -> str:
    parts = []
    # the strip slides on the table: planar joints with dry friction, no table contact
    parts.append('<body name="strip" pos="0 0 0">')
    parts.append('<joint name="strip/x" type="slide" axis="1 0 0" damping="30" frictionloss="6"/>')
    parts.append('<joint name="strip/y" type="slide" axis="0 1 0" damping="30" frictionloss="6"/>')
    parts.append(
        '<joint name="strip/yaw" type="hinge" axis="0 0 1" damping="2" frictionloss="0.4"/>'
    )
    for name, half, pos in _strip_geoms():
        parts.append(
            f'<geom name="strip/{name}" type="box" size="{_f(half)}" pos="{_f(pos)}" '
            f'material="strip" mass="0.08" friction="0.8 0.005 0.0001" {_FIXTURE}/>'
        )
    parts.append("</body>")
    bodies = {
        # compiled at its largest (unseen) size so bounding volumes cover every variant;
        # configurations set their own size through info["geom_size"]
        "small": [("body", "box", TALL_SMALL_BODY)],
        "round": [("body", "capsule", ROUND_BODY)],
        "rectangular": [("neck", "box", RECT_NECK), ("body", "box", RECT_BODY)],
    }
    for i, name in enumerate(CHARGERS):
        x, y = PARK[i]
        parts.append(f'<body name="{name}" pos="{x} {y} 0">')
        parts.append(f'<freejoint name="{name}"/>')
        parts.append(
            f'<geom name="{name}/base" type="box" size="{_f(BASE_HALF)}" pos="0 0 {BASE_HALF[2]}" '
            f'material="{name}" mass="{0.2 * MASS[i]:.4g}" friction="1 0.005 0.0001" {_BASE}/>'
        )
        for part, kind, (half, pos) in bodies[name]:
            size = _f(half[:2]) if kind == "capsule" else _f(half)
            contact = _BODY if part == "body" else _BASE
            parts.append(
                f'<geom name="{name}/{part}" type="{kind}" size="{size}" pos="{_f(pos)}" '
                f'material="{name}" mass="{0.8 * MASS[i] / len(bodies[name]):.4g}" '
                f'friction="1 0.005 0.0001" {contact}/>'
            )
        parts.append("</body>")
    return "\n".join(parts)


def assets_mjcf() -> str:
    mats = [f'<material name="{n}" rgba="{_f(COLOURS[n])} 1"/>' for n in OBJECTS]
    return "\n".join(mats)


# ----------------------------------------------------------------------------- configurations


def _placements():
    """Named table placements: strip (x, y, yaw) and charger (x, y, yaw) per charger."""
    half_pi = math.pi / 2
    return {
        "A": ((0.42, 0.10, 0.0), ((0.30, -0.08, 0.0), (0.40, -0.16, 0.0), (0.27, -0.22, 0.0))),
        "B": ((0.40, -0.10, 0.0), ((0.28, 0.10, 0.3), (0.38, 0.20, 0.0), (0.24, 0.22, 0.0))),
        "C": (
            (0.34, 0.20, half_pi),
            ((0.30, -0.14, 0.0), (0.40, -0.06, 0.0), (0.42, -0.20, half_pi)),
        ),
        # unseen: chargers in front of the strip, further out
        "novel": ((0.32, 0.0, 0.0), ((0.46, -0.12, 0.6), (0.47, 0.12, 0.0), (0.50, 0.0, half_pi))),
    }


@dataclasses.dataclass(frozen=True)
class Config:
    """One plug configuration (see the module docstring)."""

    name: str  # "seen/A/3s", "unseen/placement", ...
    seen: bool
    strip: tuple[float, float, float]  # x, y, yaw of the strip on the table
    chargers: tuple[tuple[float, float, float], ...]  # x, y, yaw per charger (CHARGERS order)
    n_sockets: int
    instructed: tuple[str, ...]  # chargers the instruction asks for
    strip_colour: tuple[float, float, float]
    tall_small: bool  # the unseen taller small charger


def config_table() -> tuple[Config, ...]:
    """The 12 configurations (see module docstring)."""
    pl = _placements()
    out = []
    pairs = {"A": "small", "B": "round", "C": "small"}
    for place in ("A", "B", "C"):
        strip, chargers = pl[place]
        for variant in ("3s", "3s_flipped", "2s"):
            yaw = strip[2] + (math.pi if variant == "3s_flipped" else 0.0)
            out.append(
                Config(
                    name=f"seen/{place}/{variant}",
                    seen=True,
                    strip=(strip[0], strip[1], yaw),
                    chargers=chargers,
                    n_sockets=2 if variant == "2s" else 3,
                    instructed=CHARGERS if variant != "2s" else (pairs[place], "rectangular"),
                    strip_colour=COLOURS["strip"],
                    tall_small=False,
                )
            )
    unseen = (
        ("unseen/placement", "novel", "strip", False),
        ("unseen/strip_colour", "A", "strip_unseen", False),
        ("unseen/charger_shape", "B", "strip", True),
    )
    for name, place, colour, tall in unseen:
        strip, chargers = pl[place]
        out.append(
            Config(
                name=name,
                seen=False,
                strip=strip,
                chargers=chargers,
                n_sockets=3,
                instructed=CHARGERS,
                strip_colour=COLOURS[colour],
                tall_small=tall,
            )
        )
    return tuple(out)


CONFIG_NAMES = tuple(c.name for c in config_table())
SEEN = tuple(n for n in CONFIG_NAMES if n.startswith("seen/"))
UNSEEN = tuple(n for n in CONFIG_NAMES if n.startswith("unseen/"))


# ----------------------------------------------------------------------------- model


class Layout:
    """Static indices into the compiled model (Python ints; computed once)."""

    def __init__(self, mj):
        self.charger_body = tuple(mj.body(n).id for n in CHARGERS)
        self.charger_qpos = tuple(int(mj.jnt_qposadr[mj.joint(n).id]) for n in CHARGERS)
        self.charger_qvel = tuple(int(mj.jnt_dofadr[mj.joint(n).id]) for n in CHARGERS)
        self.strip_qpos = tuple(
            int(mj.jnt_qposadr[mj.joint(f"strip/{a}").id]) for a in ("x", "y", "yaw")
        )
        arm = robot.arm_addresses(mj)
        self.arm_qpos, self.arm_qvel, self.finger_qpos = arm.arm_qpos, arm.arm_qvel, arm.finger_qpos
        self.tool_site = arm.tool_site
        self.small_body_geom = mj.geom("small/body").id
        self.body_geom = tuple(mj.geom(f"{n}/body").id for n in CHARGERS)
        self.cap_geom = mj.geom("strip/cap").id


def scene_xml(sim: base.SimConfig = base.SimConfig()) -> str:
    cam = camera.mjcf(camera.default_camera())
    return base.scene_mjcf("plug", bodies_mjcf(), assets_mjcf(), sim, cam)


def make_model(sim: base.SimConfig = base.SimConfig()):
    """(MjModel, mjx.Model, Layout) of the plug scene: one model for every configuration."""
    mj, mx = base.compile_model(scene_xml(sim))
    return mj, mx, Layout(mj)


def make_params(
    sim: base.SimConfig = base.SimConfig(),
    max_steps: int = 900,
    engine: str = "mjx",
    threads: int | None = None,
    hidden: dict | None = None,
) -> base.EnvParams:
    """Model and configuration table; engine `mjx` | `c` (MuJoCo C on `threads` host
    threads); hidden: {name: (lo, hi)} overriding HIDDEN's ranges (equal ends fix one)."""
    mj, mx, layout = make_model(sim)
    configs = config_table()
    geom_size = np.repeat(mj.geom_size[None].astype(np.float32), len(configs), 0)
    geom_pos = np.repeat(mj.geom_pos[None].astype(np.float32), len(configs), 0)
    for i, c in enumerate(configs):
        small = TALL_SMALL_BODY if c.tall_small else SMALL_BODY
        geom_size[i, layout.small_body_geom], geom_pos[i, layout.small_body_geom] = small
        geom_pos[i, layout.cap_geom] = CAP_IN_SOCKET2 if c.n_sockets == 2 else CAP_BURIED
    table = {
        "n_sockets": np.array([c.n_sockets for c in configs], np.int32),
        "instructed": np.array([[n in c.instructed for n in CHARGERS] for c in configs]),
        "strip_pose": np.array([c.strip for c in configs], np.float32),
        "charger_pose": np.array([c.chargers for c in configs], np.float32),
        "strip_colour": np.array([c.strip_colour for c in configs], np.float32),
        "seen": np.array([c.seen for c in configs]),
        "geom_size": geom_size,
        "geom_pos": geom_pos,
    }
    return base.env_params(
        mj, mx, table, CONFIG_NAMES, sim, max_steps, engine, threads, HIDDEN, hidden
    )


@functools.cache
def layout() -> Layout:
    """Static indices of the plug model (the MJCF is fixed, so they never change)."""
    return Layout(mujoco.MjModel.from_xml_string(scene_xml()))


# ----------------------------------------------------------------------------- state


def object_features(params: base.EnvParams, data: mjx.Data, info: dict) -> dict:
    """Per-object features [4, ...] for small, round, rectangular, strip."""
    lay = layout()
    cfg = jax.tree.map(lambda a: a[info["config_id"]], params.configs)
    pos = jnp.concatenate([data.xpos[jnp.array(lay.charger_body)], strip_pose3(data)[None]], 0)
    quat = jnp.concatenate(
        [data.xquat[jnp.array(lay.charger_body)], spatial.yaw_quat(strip_yaw(data))[None]], 0
    )
    size = jnp.concatenate([charger_half_extents(info), jnp.array([STRIP_HALF])], 0)
    colour = jnp.array([COLOURS[n] for n in CHARGERS] + [COLOURS["strip"]], jnp.float32)
    colour = colour.at[3].set(cfg["strip_colour"])
    present = jnp.concatenate([cfg["instructed"], jnp.ones(1, bool)])
    return {"pos": pos, "quat": quat, "size": size, "colour": colour, "present": present}


def strip_yaw(data: mjx.Data) -> jax.Array:
    return data.qpos[layout().strip_qpos[2]]


def strip_pose3(data: mjx.Data) -> jax.Array:
    """Strip origin (x, y, 0) in the world."""
    q = data.qpos[jnp.array(layout().strip_qpos[:2])]
    return jnp.concatenate([q, jnp.zeros(1)])


def charger_half_extents(info: dict) -> jax.Array:
    """[3, 3] body half extents (box-equivalent; a capsule's is r, r, r + half-length)."""
    size = info["geom_size"][jnp.array(layout().body_geom)]
    r, hl = size[1, 0], size[1, 1]
    # the rectangular body as nominal: its length varies per episode, unseen (HIDDEN)
    return size.at[1].set(jnp.stack([r, r, r + hl])).at[2].set(jnp.array(RECT_BODY[0]))


def observe(params: base.EnvParams, data: mjx.Data, info: dict) -> jax.Array:
    """Proprioception (arm q, qdot, finger slides) + per-object pose/size/colour/class/present."""
    lay = layout()
    feats = object_features(params, data, info)
    classes = jnp.eye(len(OBJECTS))
    per_object = jnp.concatenate(
        [
            feats["pos"],
            feats["quat"],
            feats["size"],
            feats["colour"],
            classes,
            feats["present"][:, None],
        ],
        axis=1,
    )
    proprio = robot.proprio(data, lay)
    n_sockets = params.configs["n_sockets"][info["config_id"]].astype(jnp.float32)
    return jnp.concatenate([proprio, per_object.reshape(-1), n_sockets[None]]).astype(jnp.float32)


PROPRIO_DIM = robot.PROPRIO_DIM
OBJECT_DIM = 3 + 4 + 3 + 3 + len(OBJECTS) + 1
OBS_DIM = PROPRIO_DIM + len(OBJECTS) * OBJECT_DIM + 1


def object_position(obs: jax.Array, index: int) -> jax.Array:
    """World position [..., 3] of object `index` (OBJECTS order) from observations [..., OBS_DIM]."""
    return unpack_obs(obs)["pos"][..., index, :]


def unpack_obs(obs: jax.Array) -> dict:
    """Named views of observations [..., OBS_DIM] (see `observe`); objects in OBJECTS order.

    arm_q [..., 6], arm_qd [..., 6], fingers [..., 2] (each pad's slide, 0 = closed),
    pos [..., 4, 3], quat [..., 4, 4] (w, x, y, z), size [..., 4, 3] (box half extents),
    colour [..., 4, 3], class_id [..., 4], present [..., 4] bool, n_sockets [...] int.
    """
    per = obs[..., PROPRIO_DIM : PROPRIO_DIM + len(OBJECTS) * OBJECT_DIM]
    per = per.reshape(per.shape[:-1] + (len(OBJECTS), OBJECT_DIM))
    return {
        **robot.unpack_proprio(obs),
        "pos": per[..., 0:3],
        "quat": per[..., 3:7],
        "size": per[..., 7:10],
        "colour": per[..., 10:13],
        "class_id": jnp.argmax(per[..., 13 : 13 + len(OBJECTS)], axis=-1),
        "present": per[..., -1] > 0.5,
        "n_sockets": jnp.round(obs[..., -1]).astype(jnp.int32),
    }


def held(data: mjx.Data, info: dict) -> jax.Array:
    """bool[3]: the charger is squeezed between the closed finger pads."""
    lay = layout()
    tool_pos, tool_rot = data.site_xpos[lay.tool_site], data.site_xmat[lay.tool_site].reshape(3, 3)
    centre = data.geom_xpos[jnp.array(lay.body_geom)]
    local = (centre - tool_pos) @ tool_rot  # [3, 3] in the tool frame
    half_w = charger_half_extents(info)[:, 0]
    fingers = data.qpos[jnp.array(lay.finger_qpos)]
    squeezing = jnp.all(jnp.abs(fingers[None, :] - half_w[:, None]) < 0.004, axis=1)
    closing = data.ctrl[robot.N_ARM] < 0.5 * robot.FINGER_TRAVEL
    between = (
        (jnp.abs(local[:, 0]) < 0.015)
        & (jnp.abs(local[:, 1]) < 0.008)
        & (jnp.abs(local[:, 2]) < 0.02)
    )
    return between & squeezing & closing


SEAT_ANGLE_TOL = 0.2  # rad: largest tilt and keying yaw error of a seated plug


def seated(
    pos: jax.Array, rot: jax.Array, strip_pos: jax.Array, strip_yaw: jax.Array, n_sockets
) -> jax.Array:
    """bool[3 chargers, MAX_SOCKETS]: the charger's plug is in that pocket, upright and keyed.

    pos [3, 3] plug bottom centres (the charger origins) and rot [3, 3, 3] their frames, in
    the world; strip_pos [3] the strip origin, strip_yaw its yaw; n_sockets of the strip.
    The one definition of "seated": `evaluate` calls it on simulator poses, the scene
    graph's `inside_socket` relation on observed ones.
    """
    rel = (pos - strip_pos) @ spatial.yaw_matrix(strip_yaw)  # strip frame
    dy = rel[:, None, 1] - socket_y()[None, :]
    in_xy = (jnp.abs(rel[:, None, 0]) < SEAT_XY_TOL) & (jnp.abs(dy) < SEAT_XY_TOL)
    in_z = jnp.abs(rel[:, 2] - POCKET_FLOOR) < SEAT_Z_TOL
    dyaw = spatial.wrap_angle(spatial.matrix_yaw(rot) - strip_yaw)
    keyed = jnp.stack(
        [
            jnp.abs(spatial.wrap_angle(4 * dyaw[0]))
            < 4 * SEAT_ANGLE_TOL,  # square: any quarter turn
            jnp.ones((), bool),  # round
            jnp.abs(dyaw[2]) < SEAT_ANGLE_TOL,  # the rectangular plug is keyed: body extends to +y
        ]
    )
    upright = spatial.tilt(rot) < SEAT_ANGLE_TOL
    ok = (in_z & upright & keyed)[:, None] & in_xy
    return ok & (jnp.arange(MAX_SOCKETS) < n_sockets)[None, :]


def seated_sockets(params: base.EnvParams, data: mjx.Data, info: dict) -> jax.Array:
    """`seated` on the simulator's poses."""
    lay = layout()
    return seated(
        data.xpos[jnp.array(lay.charger_body)],
        data.xmat[jnp.array(lay.charger_body)].reshape(3, 3, 3),
        strip_pose3(data),
        strip_yaw(data),
        params.configs["n_sockets"][info["config_id"]],
    )


def evaluate(params: base.EnvParams, data: mjx.Data, info: dict):
    """(obs, success, failure, info) for the current physics state."""
    lay = layout()
    cfg = jax.tree.map(lambda a: a[info["config_id"]], params.configs)
    instructed = cfg["instructed"]
    is_held = held(data, info)
    seated = jnp.any(seated_sockets(params, data, info), axis=1) & ~is_held
    pos = data.xpos[jnp.array(lay.charger_body)]
    rot = data.xmat[jnp.array(lay.charger_body)].reshape(3, 3, 3)
    speed = jnp.stack([jnp.linalg.norm(data.qvel[a : a + 3]) for a in lay.charger_qvel])
    elevated = pos[:, 2] > -jnp.array(SUNK) + 0.008
    resting = elevated & ~is_held & ~seated & (speed < 0.03)
    rest_count = jnp.where(resting, info["rest_count"] + 1, 0)
    jammed = rest_count >= REST_STEPS
    off_table = (
        (pos[:, 0] < TABLE_X[0])
        | (pos[:, 0] > TABLE_X[1])
        | (pos[:, 1] < TABLE_Y[0])
        | (pos[:, 1] > TABLE_Y[1])
        | (pos[:, 2] < -0.2)
    )
    tipped = (spatial.tilt(rot) > 0.8) & ~is_held
    strip_xy = strip_pose3(data)[:2]
    displaced = (jnp.linalg.norm(strip_xy - info["strip_pose0"][:2]) > STRIP_SHIFT_TOL) | (
        jnp.abs(spatial.wrap_angle(strip_yaw(data) - info["strip_pose0"][2])) > STRIP_YAW_TOL
    )
    charger_failed = instructed & (jammed | off_table | tipped)
    success = jnp.all(seated | ~instructed)
    failure = jnp.any(charger_failed) | displaced
    info = {
        **info,
        "rest_count": rest_count,
        "seated": seated,
        "held": is_held,
        "failure_cause": jnp.stack(
            [
                jnp.any(instructed & jammed),
                jnp.any(instructed & off_table),
                jnp.any(instructed & tipped),
                displaced,
            ]
        ),
    }
    return observe(params, data, info), success, failure, info


FAILURE_CAUSES = ("jammed", "off_table", "tipped", "strip_displaced")


def reset(params: base.EnvParams, key: jax.Array, config_id: jax.Array) -> base.EnvState:
    """A fresh episode of configuration `config_id` with randomised placements."""
    lay = layout()
    cfg = jax.tree.map(lambda a: a[config_id], params.configs)
    k_strip, k_xy, k_yaw, k_hidden = jax.random.split(key, 4)
    strip = cfg["strip_pose"] + jax.random.uniform(k_strip, (3,), minval=-1, maxval=1) * jnp.array(
        [0.01, 0.01, 0.05]
    )
    xy = cfg["charger_pose"][:, :2] + jax.random.uniform(
        k_xy, (N_CHARGERS, 2), minval=-0.01, maxval=0.01
    )
    yaw = cfg["charger_pose"][:, 2] + jax.random.uniform(
        k_yaw, (N_CHARGERS,), minval=-0.15, maxval=0.15
    )
    park = jnp.array(PARK)
    xy = jnp.where(cfg["instructed"][:, None], xy, park)
    z = -jnp.array(SUNK) + 0.0005  # body bottom just above the table
    qpos = jnp.asarray(params.model.qpos0)
    qpos = qpos.at[jnp.array(lay.arm_qpos)].set(jnp.array(robot.HOME_Q))
    qpos = qpos.at[jnp.array(lay.finger_qpos)].set(robot.FINGER_TRAVEL)
    qpos = qpos.at[jnp.array(lay.strip_qpos)].set(strip)
    for i, adr in enumerate(lay.charger_qpos):
        qpos = qpos.at[adr : adr + 3].set(jnp.concatenate([xy[i], z[i : i + 1]]))
        qpos = qpos.at[adr + 3 : adr + 7].set(spatial.yaw_quat(yaw[i]))
    hidden = base.draw_hidden(params, k_hidden)
    rect = lay.body_geom[CHARGERS.index("rectangular")]
    info = {
        **base.episode_info(params),
        "config_id": jnp.asarray(config_id, jnp.int32),
        "hidden": hidden,
        "geom_size": cfg["geom_size"].at[rect, 1].set(hidden["rect_half_length"]),
        "geom_pos": cfg["geom_pos"],
        "strip_pose0": strip,
        "rest_count": jnp.zeros(N_CHARGERS, jnp.int32),
        "seated": jnp.zeros(N_CHARGERS, bool),
        "held": jnp.zeros(N_CHARGERS, bool),
        "failure_cause": jnp.zeros(len(FAILURE_CAUSES), bool),
    }
    return base.initial_state(params, qpos, info, evaluate)


home_action = base.home_action


def step(params: base.EnvParams, state: base.EnvState, action: jax.Array) -> base.EnvState:
    """One 20 Hz control step: action = 6 joint targets (rad) + gripper command in [0, 1]."""
    return base.advance(params, state, action, evaluate)


def operator_scene(view: dict, verb, obj, target) -> task.OperatorScene:
    """Where the operator's motions go for edge (verb, charger obj, socket target).

    The plug's bottom centre goes to the pocket floor; the square plug keeps its nearest
    quarter turn, the round one any yaw, the rectangular one is keyed to the strip.
    """
    lay = layout()
    body = jnp.array(lay.charger_body)[obj]
    origin = view["xpos"][body]
    obj_yaw = spatial.matrix_yaw(view["xmat"][body].reshape(3, 3))
    strip_xy = view["qpos"][jnp.array(lay.strip_qpos[:2])]
    strip_yaw = view["qpos"][lay.strip_qpos[2]]
    local = jnp.array([0.0, 0.0, POCKET_FLOOR]).at[1].set(socket_y()[target])
    slot = jnp.concatenate([strip_xy, jnp.zeros(1)]) + spatial.yaw_matrix(strip_yaw) @ local
    quarter = jnp.pi / 2
    goal_yaw = jnp.stack(
        [strip_yaw + jnp.round((obj_yaw - strip_yaw) / quarter) * quarter, obj_yaw, strip_yaw]
    )[obj]
    del verb  # grasp and insert share the geometry
    return task.OperatorScene(
        object_origin=origin,
        object_yaw=obj_yaw,
        grasp_point=view["geom_xpos"][jnp.array(lay.body_geom)[obj]],
        goal_yaw=goal_yaw,
        slot=slot,
        **task.no_push(origin, obj_yaw),
    )


# ----------------------------------------------------------------------------- plans

GRASP, INSERT = task.verb_id("grasp"), task.verb_id("insert")


def plan(order, n_sockets: int = 3) -> tuple[np.ndarray, int]:
    """Grasp/insert edges for a charger order (names), filling sockets right to left."""
    edges = []
    for socket, name in enumerate(order):
        if socket >= n_sockets:
            raise ValueError(
                f"order {order} has more chargers than the strip's {n_sockets} sockets"
            )
        if name not in CHARGERS:
            raise ValueError(f"unknown charger {name!r}; known: {', '.join(CHARGERS)}")
        edges += [(GRASP, CHARGERS.index(name), 0), (INSERT, CHARGERS.index(name), socket)]
    return task.pad_plan(edges)


def paths(config: Config) -> list[tuple[str, tuple[np.ndarray, int]]]:
    """Every order of the instructed chargers: "3s/small>round>rectangular"."""
    return [
        (f"{config.n_sockets}s/{'>'.join(order)}", plan(order, config.n_sockets))
        for order in itertools.permutations(config.instructed)
    ]


def instructed(config: Config) -> tuple[str, ...]:
    return tuple(n for n in CHARGERS if n in config.instructed)


# ----------------------------------------------------------------------------- perception

SOCKETS = tuple(f"socket_{k}" for k in range(MAX_SOCKETS))
CLASSES = OBJECTS + SOCKETS  # the scene graph's objects: chargers, strip, its sockets
SOCKET_CLASSES = tuple(CLASSES.index(s) for s in SOCKETS)


def scene_objects(u: dict) -> dict:
    """Per scene object (CLASSES order: chargers, strip, sockets) from `unpack_obs`: class
    [7] (into CLASSES), valid, centre [7, 3] (box centre), rot [7, 3, 3], half [7, 3], rgb."""
    n = N_CHARGERS
    rot = spatial.quat_matrix(u["quat"])  # [4, 3, 3]
    # charger origins are the plug bottoms, SUNK below the body; the strip's is its base
    lift = jnp.array(SUNK + (0.0,), jnp.float32) + u["size"][:, 2]
    centre = u["pos"] + rot[..., :, 2] * lift[:, None]
    strip_pos, strip_rot = u["pos"][n], rot[n]
    wall = (STRIP_TOP - POCKET_FLOOR) / 2
    pocket_local = jnp.stack(
        [jnp.zeros(MAX_SOCKETS), socket_y(), jnp.full(MAX_SOCKETS, POCKET_FLOOR + wall)], axis=1
    )
    pocket_centre = strip_pos + pocket_local @ strip_rot.T
    pocket_half = jnp.array([POCKET_HALF, POCKET_HALF, wall], jnp.float32)
    return {
        "class": jnp.concatenate([u["class_id"], jnp.array(SOCKET_CLASSES)]),
        "valid": jnp.concatenate([u["present"], jnp.arange(MAX_SOCKETS) < u["n_sockets"]]),
        "centre": jnp.concatenate([centre, pocket_centre]),
        "rot": jnp.concatenate([rot, jnp.broadcast_to(strip_rot, (MAX_SOCKETS, 3, 3))]),
        "half": jnp.concatenate([u["size"], jnp.broadcast_to(pocket_half, (MAX_SOCKETS, 3))]),
        "rgb": jnp.concatenate([u["colour"], jnp.broadcast_to(u["colour"][n], (MAX_SOCKETS, 3))]),
    }


def scene_relations(u: dict, objs: dict) -> list:
    """inside_socket (`seated` on the observed poses) and blocks: a seated charger blocks a
    free socket whose pocket its body covers in plan view."""
    n = N_CHARGERS
    rot = spatial.quat_matrix(u["quat"][:n])
    strip_pos, strip_rot = u["pos"][n], spatial.quat_matrix(u["quat"][n])
    strip_yaw = spatial.matrix_yaw(strip_rot)
    is_seated = seated(u["pos"][:n], rot, strip_pos, strip_yaw, u["n_sockets"])
    is_seated = is_seated & u["present"][:n, None]
    dyaw = spatial.wrap_angle(spatial.matrix_yaw(rot) - strip_yaw)
    body = (objs["centre"][:n] - strip_pos) @ strip_rot
    c, s = jnp.abs(jnp.cos(dyaw)), jnp.abs(jnp.sin(dyaw))
    hx, hy = u["size"][:n, 0], u["size"][:n, 1]
    reach_x, reach_y = c * hx + s * hy, s * hx + c * hy
    covers = (
        jnp.abs(body[:, None, 1] - socket_y()[None, :]) < (reach_y + POCKET_HALF)[:, None]
    ) & (jnp.abs(body[:, 0]) < reach_x + POCKET_HALF)[:, None]
    free = (jnp.arange(MAX_SOCKETS) < u["n_sockets"]) & ~jnp.any(is_seated, axis=0)
    blocks = jnp.any(is_seated, axis=1)[:, None] & covers & free[None, :]
    subject = jnp.broadcast_to(objs["class"][:n, None], (n, MAX_SOCKETS))
    socket = jnp.broadcast_to(jnp.array(SOCKET_CLASSES)[None, :], (n, MAX_SOCKETS))
    return [(subject, "inside_socket", socket, is_seated), (subject, "blocks", socket, blocks)]


def event_labels(obs: jax.Array) -> task.EventLabels:
    """A close event grasps the charger nearest the tool; an open one inserts it in the
    socket nearest it."""
    geo = scene_objects(unpack_obs(obs))
    n = N_CHARGERS
    charger = task.nearest(robot.tool_position(obs), geo["centre"][:n], geo["valid"][:n])
    socket = task.nearest(
        geo["centre"][charger, :2], geo["centre"][n + 1 :, :2], geo["valid"][n + 1 :]
    )
    return task.EventLabels(
        close=jnp.stack([jnp.int32(GRASP), charger, jnp.int32(0)]),
        open=jnp.stack([jnp.int32(INSERT), charger, socket]),
        pass_x=jnp.zeros(()),
    )


def pass_edge(pass_x: jax.Array) -> jax.Array:
    """The plug task has no open -> open edges."""
    del pass_x
    return jnp.array([task.UNLABELLED, 0, 0], jnp.int32)


TASK = task.Task(
    name=NAME,
    objects=OBJECTS,
    classes=CLASSES,
    roles=tuple(CHARGERS.index(c) if c in CHARGERS else -1 for c in CLASSES),
    parts=SOCKETS,
    graspable=CHARGERS,
    verbs=(("grasp", (0, 1, 2)), ("insert", (0, 1, 2))),
    configs=config_table(),
    obs_dim=OBS_DIM,
    failure_causes=FAILURE_CAUSES,
    table_x=TABLE_X,
    table_y=TABLE_Y,
    instruction=("insert", task.Many(CHARGERS, "a charger")),
    **task.hooks(globals()),
)
