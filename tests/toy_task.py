"""A third task family, written as a newcomer would add one: push a block past a line.

Everything a family provides is here (`TASK`); the only other change a real family needs
is its entry in `vinejax.envs.registry.FAMILIES` (the test patches the registry instead).
Its class word ("box") is already in the vocabulary, so no token ids move.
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

NAME = "toy_push"
OBJECTS = ("block",)
CLASSES = ("box",)
HALF = (0.025, 0.06, 0.02)  # block half extents (m): wider than the open fingers, which push it
COLOUR = (0.85, 0.15, 0.15)
PUSH_BY = 0.08  # m the operator pushes
GOAL = 0.05  # m the block must travel along +x to succeed
TABLE_X, TABLE_Y = (-0.35, 0.80), (-0.60, 0.60)
FAILURE_CAUSES = ("off_table", "tipped")
PUSH = task.verb_id("push")


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    seen: bool
    block_xy: tuple[float, float]


CONFIGS = (Config("seen/centre", True, (0.36, 0.0)), Config("unseen/left", False, (0.36, 0.08)))
CONFIG_NAMES = tuple(c.name for c in CONFIGS)


def scene_xml(sim: base.SimConfig = base.SimConfig()) -> str:
    hx, hy, hz = HALF
    bits = f'contype="{BIT_BODY}" conaffinity="{BIT_TABLE | BIT_FIXTURE | BIT_FINGER | BIT_BODY}"'
    block = f"""
    <body name="block" pos="0.36 0 {hz}">
      <freejoint name="block"/>
      <geom name="block" type="box" size="{hx} {hy} {hz}" mass="0.15" rgba="{" ".join(map(str, COLOUR))} 1"
            friction="0.6 0.005 0.0001" {bits}/>
    </body>"""
    return base.scene_mjcf(NAME, block, "", sim, camera.mjcf(camera.default_camera()))


class Layout:
    def __init__(self, mj):
        self.block_body = mj.body("block").id
        self.block_qpos = int(mj.jnt_qposadr[mj.joint("block").id])
        arm = robot.arm_addresses(mj)
        self.arm_qpos, self.arm_qvel, self.finger_qpos = arm.arm_qpos, arm.arm_qvel, arm.finger_qpos
        self.tool_site = arm.tool_site


@functools.cache
def layout() -> Layout:
    return Layout(mujoco.MjModel.from_xml_string(scene_xml()))


def make_params(sim=base.SimConfig(), max_steps=300, engine="c", threads=None) -> base.EnvParams:
    mj, mx = base.compile_model(scene_xml(sim))
    table = {
        "block_xy": np.array([c.block_xy for c in CONFIGS], np.float32),
        "seen": np.array([c.seen for c in CONFIGS]),
    }
    return base.env_params(mj, mx, table, CONFIG_NAMES, sim, max_steps, engine, threads, {}, None)


PROPRIO_DIM = robot.PROPRIO_DIM
OBS_DIM = PROPRIO_DIM + 3 + 4 + 3 + 3


def observe(params, data, info) -> jax.Array:
    lay = layout()
    return jnp.concatenate(
        [
            robot.proprio(data, lay),
            data.xpos[lay.block_body],
            data.xquat[lay.block_body],
            jnp.array(HALF),
            jnp.array(COLOUR),
        ]
    ).astype(jnp.float32)


def unpack_obs(obs: jax.Array) -> dict:
    o = PROPRIO_DIM
    return {
        **robot.unpack_proprio(obs),
        "pos": obs[..., None, o : o + 3],
        "quat": obs[..., None, o + 3 : o + 7],
        "size": obs[..., None, o + 7 : o + 10],
        "colour": obs[..., None, o + 10 : o + 13],
        "class_id": jnp.zeros(obs.shape[:-1] + (1,), jnp.int32),
        "present": jnp.ones(obs.shape[:-1] + (1,), bool),
    }


def evaluate(params, data, info):
    lay = layout()
    pos = data.xpos[lay.block_body]
    rot = data.xmat[lay.block_body].reshape(3, 3)
    off_table = (pos[0] < TABLE_X[0]) | (pos[0] > TABLE_X[1]) | (pos[2] < -0.05)
    tipped = spatial.tilt(rot) > 0.6
    success = (pos[0] - info["block_x0"] > GOAL) & ~tipped
    info = {**info, "failure_cause": jnp.stack([off_table, tipped])}
    return observe(params, data, info), success, off_table | tipped, info


def reset(params, key, config_id) -> base.EnvState:
    lay = layout()
    xy = params.configs["block_xy"][config_id] + jax.random.uniform(
        key, (2,), minval=-0.01, maxval=0.01
    )
    qpos = jnp.asarray(params.model.qpos0)
    qpos = qpos.at[jnp.array(lay.arm_qpos)].set(jnp.array(robot.HOME_Q))
    qpos = qpos.at[jnp.array(lay.finger_qpos)].set(robot.FINGER_TRAVEL)
    qpos = qpos.at[lay.block_qpos : lay.block_qpos + 3].set(jnp.append(xy, HALF[2]))
    info = {
        **base.episode_info(params),
        "config_id": jnp.asarray(config_id, jnp.int32),
        "block_x0": xy[0],
        "failure_cause": jnp.zeros(len(FAILURE_CAUSES), bool),
    }
    return base.initial_state(params, qpos, info, evaluate)


def step(params, state, action):
    return base.advance(params, state, action, evaluate)


def operator_scene(view, verb, obj, target) -> task.OperatorScene:
    """Push along +x from the block's robot side, pads 10 mm above the table."""
    del verb, obj, target
    lay = layout()
    origin = view["xpos"][lay.block_body]
    yaw = spatial.matrix_yaw(view["xmat"][lay.block_body].reshape(3, 3))
    start = origin + jnp.array([-(HALF[0] + robot.PAD_HALF[0] + 0.006), 0.0, 0.022 - origin[2]])
    return task.OperatorScene(
        object_origin=origin,
        object_yaw=yaw,
        grasp_point=origin,
        goal_yaw=yaw,
        slot=origin,
        push_start=start,
        push_end=start + jnp.array([PUSH_BY, 0.0, 0.0]),
        push_yaw=robot.neutral_yaw(start[:2], jnp.array([0.0, jnp.pi])),
    )


def scene_objects(u: dict) -> dict:
    return {
        "class": u["class_id"],
        "valid": u["present"],
        "centre": u["pos"],
        "rot": spatial.quat_matrix(u["quat"]),
        "half": u["size"],
        "rgb": u["colour"],
    }


def event_labels(obs) -> task.EventLabels:
    no_edge = jnp.array([task.UNLABELLED, 0, 0], jnp.int32)  # nothing is grasped here
    return task.EventLabels(close=no_edge, open=no_edge, pass_x=jnp.zeros(()))


def paths(config: Config):
    return [("push", task.pad_plan([(PUSH, 0, 0)]))]


def instructed(config: Config) -> tuple[str, ...]:
    return CLASSES


def scene_relations(u: dict, objs: dict) -> list:
    return []  # on_table and left_of, which phi derives for every task, are enough here


def pass_edge(pass_x: jax.Array) -> jax.Array:
    return jnp.array([PUSH, 0, 0], jnp.int32)


home_action = base.home_action

TASK = task.Task(
    name=NAME,
    objects=OBJECTS,
    classes=CLASSES,
    roles=(0,),
    parts=(),
    graspable=CLASSES,
    verbs=(("push", (0,)),),
    configs=CONFIGS,
    obs_dim=OBS_DIM,
    failure_causes=FAILURE_CAUSES,
    table_x=TABLE_X,
    table_y=TABLE_Y,
    instruction=("push", task.One(CLASSES, "a block")),
    **task.hooks(globals()),
)
