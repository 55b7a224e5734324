"""What a task family provides, as one typed record (`Task`), and the records its hooks return.

Every layer above the environments (operators, segmentation, scene graphs, text,
datasets, the CLI) reaches a task only through its `Task`, found by name in
`vinejax.envs.registry`; none of them names a task. A task module builds its `TASK`
from its own functions and constants; adding a task family is one module and one line
in the registry.

Conventions the hooks share:
- objects: the task's object roles, in the order of its observation (`unpack_obs`) and of
  the object index an edge (verb, object, target) names;
- classes: the class words its scene graphs can show; hooks speak of classes by their
  index into `Task.classes` (local ids), `vinejax.scene.graph` maps them to the global
  vocabulary;
- verbs: names from `base.VERBS`; plans are int32[MAX_EDGES, 3] edges padded with zeros.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.envs import base
from vinejax.types import pytree_dataclass

MAX_EDGES = 6  # edges of the longest plan of any task
UNLABELLED = -1  # the verb of an event a task has no edge for
NONE = -1  # no referent: the object of a unary relation, no held object


def pad_plan(edges) -> tuple[np.ndarray, int]:
    """(int32[MAX_EDGES, 3] plan, length) of a list of (verb id, object, target) edges."""
    if len(edges) > MAX_EDGES:
        raise ValueError(f"a plan of {len(edges)} edges exceeds MAX_EDGES={MAX_EDGES}")
    plan = np.zeros((MAX_EDGES, 3), np.int32)
    if edges:
        plan[: len(edges)] = np.asarray(edges, np.int32)
    return plan, len(edges)


def verb_id(name: str) -> int:
    """Index of a verb name in base.VERBS (ValueError names an unknown verb)."""
    if name not in base.VERBS:
        raise ValueError(f"unknown verb {name!r}; known: {', '.join(base.VERBS)}")
    return base.VERBS.index(name)


@pytree_dataclass
class OperatorScene:
    """Where the scripted operator's motions go for one edge (world frame, metres/radians)."""

    object_origin: jax.Array  # [3] the edge object's body origin
    object_yaw: jax.Array  # [] its yaw
    grasp_point: jax.Array  # [3] where the fingers close on it
    goal_yaw: jax.Array  # [] object yaw to set it down at
    slot: jax.Array  # [3] where its origin goes when set down (insert, place, put)
    push_start: jax.Array  # [3] pad position where a push / close starts
    push_end: jax.Array  # [3] ... and ends
    push_yaw: jax.Array  # [] tool yaw during the push


def no_push(origin: jax.Array, yaw: jax.Array) -> dict:
    """push_* fields of a scene whose task has no push: a push would stay where it is."""
    return {"push_start": origin, "push_end": origin, "push_yaw": yaw}


@pytree_dataclass
class EventLabels:
    """What a gripper event at one frame would be labelled (`vinejax.data.segment`)."""

    close: jax.Array  # int32[3] edge an open -> closed event ends (a grasp / pick)
    open: jax.Array  # int32[3] edge a closed -> open event ends (an insert / place / put)
    pass_x: jax.Array  # float32[] where an open -> open pass going down here would be (task
    # coordinate; `Task.pass_edge` turns it into the edge)


@dataclasses.dataclass(frozen=True)
class One:
    """Instruction slot: one word of `words` (`noun` names them in errors)."""

    words: tuple[str, ...]
    noun: str


@dataclasses.dataclass(frozen=True)
class Many:
    """Instruction slot: one or more words of `words`, each once, in that order."""

    words: tuple[str, ...]
    noun: str


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """A task family: its vocabulary, configurations and the hooks every layer calls.

    Hashed by identity (its hooks are functions), so it can be a static jit argument.
    """

    name: str
    objects: tuple[str, ...]  # object roles, the object index of an edge
    classes: tuple[str, ...]  # class words of its scene graphs
    roles: tuple[int, ...]  # per class: the object role it plays, -1 if an edge cannot name it
    parts: tuple[str, ...]  # classes that are parts of a fixture (never on the table, left of)
    graspable: tuple[str, ...]  # classes the arm can hold
    verbs: tuple[tuple[str, tuple[int, ...]], ...]  # (verb, the object roles it takes)
    configs: tuple[Any, ...]  # configuration records (frozen dataclasses with a `name`)
    obs_dim: int
    failure_causes: tuple[str, ...]  # the task's own causes, before base.COMMON_CAUSES
    table_x: tuple[float, float]  # table extent (leaving it fails an episode)
    table_y: tuple[float, float]
    instruction: tuple  # grammar: words and One / Many slots, between <instr> and </instr>
    # physics (envs.base protocol)
    make_params: Callable[..., base.EnvParams]
    reset: Callable  # (params, key, config_id) -> EnvState
    step: Callable  # (params, state, action) -> EnvState
    home_action: Callable[[], jax.Array]
    unpack_obs: Callable[[jax.Array], dict]
    # plans and the operator
    paths: Callable  # (config) -> [(path name, [(verb id, object, target), ...])]
    instructed: Callable  # (config) -> words filling the instruction's slots, in order
    operator_scene: Callable  # (view, verb, obj, target) -> OperatorScene
    # perception (phi) and segmentation
    scene_objects: Callable  # (unpacked obs) -> geometry per scene object, local classes
    scene_relations: Callable  # (unpacked obs, geometry) -> [(subject, predicate, object, valid)]
    event_labels: Callable  # (obs) -> EventLabels
    pass_edge: Callable  # (pass_x) -> int32[3] edge of an open -> open pass

    @property
    def config_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.configs)

    @property
    def seen(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.configs if c.seen)

    @property
    def unseen(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.configs if not c.seen)

    @property
    def verb_ids(self) -> tuple[int, ...]:
        return tuple(verb_id(v) for v, _ in self.verbs)

    def verb_objects(self, verb: int) -> tuple[int, ...]:
        """Object roles verb (an id) takes in this task (empty: not one of its verbs)."""
        return dict((verb_id(v), objs) for v, objs in self.verbs).get(int(verb), ())

    def config(self, config) -> Any:
        """The configuration record of a name or id (ValueError names a bad one)."""
        names = self.config_names
        if isinstance(config, str):
            if config not in names:
                raise ValueError(
                    f"unknown {self.name} configuration {config!r}; valid: {', '.join(names)}"
                )
            return self.configs[names.index(config)]
        i = int(config)
        if not 0 <= i < len(names):
            raise ValueError(f"{self.name} configuration id {i} out of range 0..{len(names) - 1}")
        return self.configs[i]

    def __repr__(self) -> str:
        return f"Task({self.name!r})"


# the functions of a Task, each defined by a task module under this name
HOOKS = (
    "make_params",
    "reset",
    "step",
    "home_action",
    "unpack_obs",
    "paths",
    "instructed",
    "operator_scene",
    "scene_objects",
    "scene_relations",
    "event_labels",
    "pass_edge",
)


def hooks(namespace: dict) -> dict:
    """The protocol's functions (HOOKS) a task module defines under their own names:
    `Task(name=..., ..., **hooks(globals()))`. ValueError names those it lacks."""
    missing = [h for h in HOOKS if not callable(namespace.get(h))]
    if missing:
        raise ValueError(f"a task module must define {', '.join(missing)}")
    return {h: namespace[h] for h in HOOKS}


def nearest(point: jax.Array, centres: jax.Array, valid: jax.Array) -> jax.Array:
    """int32[]: index of the valid centre [N, d] nearest point [d]."""
    d = jnp.linalg.norm(centres - point, axis=-1)
    return jnp.argmin(jnp.where(valid, d, jnp.inf)).astype(jnp.int32)
