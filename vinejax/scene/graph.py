"""phi: observation -> SceneGraph, the 2D scene graph a node of a plan is made of.

phi stands in for the paper's detector + VLM: it reads an environment observation
vector (its task's `unpack_obs` and `scene_objects`, `vinejax.envs.task`),
projects every object through the calibrated pinhole camera (`envs.camera`), and
derives relations from the same geometric tests the environments use for success
and failure. Working from observations (not `mjx.Data`) means a stored dataset of
trajectories can be turned into nodes without the simulator.

Graph contents (fixed size O objects, R relations, from `GraphConfig`):
- objects: global class id (CLASSES), colour word (nearest PALETTE colour), size word
  (SIZES, from the sum of the box half extents), 2D box quantised to `bins` per image
  axis (x_lo, y_lo, x_hi, y_hi), valid mask. Plug sockets are objects too (socket_0..2,
  the pocket's box), so a 2-socket strip shows 2 sockets and `inside_socket` points at
  a node object;
- gripper: tool point projected to bins, open/closed from the finger slides, and the
  held object (class id, or NONE) by geometry: closed fingers and an object centre
  within `held_radius` of the tool point;
- relations (subject, predicate, object) over *referents*: a class id (classes are
  unique within a task's scene) or GRIPPER; NONE as the object of a unary predicate.

Canonical form (`canonical`): objects sorted by class id, relations lexicographically by
(subject, predicate, object), invalid slots last and zeroed. So equal scenes give equal
graphs whatever order the inputs came in, and `text.serialise_node` is canonical.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.envs import base, camera, registry, robot
from vinejax.envs import task as task_protocol
from vinejax.types import pytree_dataclass, replace

# ----------------------------------------------------------------------------- words

# global class ids: every registered family's classes, in registry order
CLASSES = tuple(dict.fromkeys(c for t in registry.families() for c in t.classes))
GRIPPER = len(CLASSES)  # referent id of the gripper (the subject of `holding`)
REFERENTS = CLASSES + ("gripper",)
NONE = task_protocol.NONE  # no held object; the object of a unary relation

# Nearest-colour palette (RGB in [0, 1]); every task colour, seen or unseen, maps to the
# word a person would use (tests pin the table).
PALETTE = (
    ("white", (0.95, 0.95, 0.93)),
    ("grey", (0.60, 0.62, 0.65)),
    ("black", (0.10, 0.10, 0.10)),
    ("red", (0.85, 0.15, 0.15)),
    ("orange", (0.95, 0.55, 0.15)),
    ("yellow", (0.90, 0.80, 0.25)),
    ("green", (0.20, 0.70, 0.30)),
    ("blue", (0.20, 0.40, 0.80)),
    ("brown", (0.55, 0.40, 0.25)),
    ("pink", (0.90, 0.60, 0.60)),
)
COLOURS = tuple(name for name, _ in PALETTE)
# "small" is a plug charger's class word, so the size words avoid it
SIZES = ("little", "medium", "large")

PREDICATES = (
    "on_table",
    "in_drawer",
    "inside_socket",
    "blocks",
    "holding",
    "left_of",
    "drawer_open",
    "drawer_closed",
)
# (subject kind, object kind) per predicate. Kinds: "object" any object of the node,
# "socket" a socket of the node, "drawer" the drawer of the node, "gripper", None (unary).
# A binary relation between objects never relates an object to itself.
PREDICATE_ARGS = {
    "on_table": ("object", None),
    "in_drawer": ("object", None),
    "inside_socket": ("object", "socket"),
    "blocks": ("object", "object"),
    "holding": ("gripper", "object"),
    "left_of": ("object", "object"),
    "drawer_open": ("drawer", None),
    "drawer_closed": ("drawer", None),
}
ON_TABLE, IN_DRAWER, INSIDE_SOCKET, BLOCKS, HOLDING, LEFT_OF, DRAWER_OPEN, DRAWER_CLOSED = range(
    len(PREDICATES)
)

# receptacles, the targets of "insert" (the verb grammar of vinejax.scene.text)
SOCKETS = tuple(dict.fromkeys(p for t in registry.families() for p in t.parts))
SOCKET_CLASSES = tuple(CLASSES.index(s) for s in SOCKETS)
DRAWER_CLASS = CLASSES.index("drawer")
# objects the arm can pick up (fixtures and sockets never count as held)
GRASPABLE = tuple(CLASSES.index(c) for t in registry.families() for c in t.graspable)


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Perception errors for `perturb` (defaults: a mildly noisy detector)."""

    box_jitter_prob: float = 0.2  # per box coordinate
    box_jitter_bins: int = 1  # a jittered coordinate moves by 1..this many bins
    drop_relation_prob: float = 0.1

    def __post_init__(self):
        for name in ("box_jitter_prob", "drop_relation_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"NoiseConfig.{name}={p!r}; expected a probability in [0, 1]")
        if not isinstance(self.box_jitter_bins, int) or self.box_jitter_bins < 1:
            raise ValueError(
                f"NoiseConfig.box_jitter_bins={self.box_jitter_bins!r}; expected an int >= 1"
            )


MAX_BINS = 16  # coordinate words in the vocabulary (vinejax.scene.text) per image axis


@dataclasses.dataclass(frozen=True)
class GraphConfig:
    """Static sizes and thresholds of phi (hashable: a static argument under jit).

    max_objects: O (the plug scene has 7: three chargers, the strip, three sockets).
    max_relations: R; phi keeps the first R relations in canonical order (the plug's
      worst case is 16: 6 left_of, 4 on_table, 3 inside_socket, 2 blocks, 1 holding).
    bins: quantisation bins per image axis (at most MAX_BINS).
    size_edges: sum of box half extents (m) separating little | medium | large: the
      small and round chargers and sockets are little, the unseen tall small charger, the
      rectangular one and the cans are medium, distractors, the strip and the drawer large.
    held_radius: object centre to tool point (m) for `held`.
    open_tol: a finger slide within this of FINGER_TRAVEL (m) is open.
    table_tol: box bottom within this of the table plane (m) for `on_table`.
    left_margin: a is left_of b when its box centre is this far left of b's (px), so an
      object and the drawer around it, whose centres nearly agree, are not ordered by noise.
    blocks: report `blocks` relations (a seated charger covering a free socket, a
      distractor in the exposed tray). Off by default: they encode the seen failure rule
      itself (and miss the unseen, height-based one), so a value model reading them is
      handed the answer; the paper's relations are coarse spatial ones from box geometry.
      On for the ablation.
    """

    max_objects: int = 7
    max_relations: int = 16
    bins: int = MAX_BINS
    size_edges: tuple[float, float] = (0.05, 0.10)
    held_radius: float = 0.02
    open_tol: float = 0.003
    table_tol: float = 0.01
    left_margin: float = 8.0
    blocks: bool = False
    noise: NoiseConfig = NoiseConfig()

    def __post_init__(self):
        for name in ("max_objects", "max_relations"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"GraphConfig.{name}={value!r}; expected an int >= 1")
        if not isinstance(self.bins, int) or not 1 <= self.bins <= MAX_BINS:
            raise ValueError(f"GraphConfig.bins={self.bins!r}; expected an int in 1..{MAX_BINS}")
        lo, hi = self.size_edges
        if not 0 < lo < hi:
            raise ValueError(f"GraphConfig.size_edges={self.size_edges!r}; expected 0 < lo < hi")


# ----------------------------------------------------------------------------- record


@pytree_dataclass
class SceneGraph:
    """A fixed-size scene graph (O objects, R relations); canonical after `canonical`."""

    obj_class: jax.Array  # int32[O] index into CLASSES (0 where invalid)
    obj_colour: jax.Array  # int32[O] index into COLOURS
    obj_size: jax.Array  # int32[O] index into SIZES
    obj_box: jax.Array  # int32[O, 4] (x_lo, y_lo, x_hi, y_hi) image bins
    obj_valid: jax.Array  # bool[O]
    gripper_xy: jax.Array  # int32[2] tool point (x, y) image bins
    gripper_open: jax.Array  # bool[]
    held: jax.Array  # int32[] class id of the held object, NONE if none
    rel_subject: jax.Array  # int32[R] referent id (a class of the node, or GRIPPER)
    rel_predicate: jax.Array  # int32[R] index into PREDICATES
    rel_object: jax.Array  # int32[R] referent id, NONE for a unary predicate
    rel_valid: jax.Array  # bool[R]

    @property
    def max_objects(self) -> int:
        return self.obj_class.shape[-1]

    @property
    def max_relations(self) -> int:
        return self.rel_subject.shape[-1]


def empty(cfg: GraphConfig = GraphConfig()) -> SceneGraph:
    """The graph with no objects and no relations (canonical padding everywhere)."""
    o, r = cfg.max_objects, cfg.max_relations
    zi = lambda *s: jnp.zeros(s, jnp.int32)
    return SceneGraph(
        obj_class=zi(o),
        obj_colour=zi(o),
        obj_size=zi(o),
        obj_box=zi(o, 4),
        obj_valid=jnp.zeros(o, bool),
        gripper_xy=zi(2),
        gripper_open=jnp.zeros((), bool),
        held=jnp.full((), NONE, jnp.int32),
        rel_subject=zi(r),
        rel_predicate=zi(r),
        rel_object=zi(r),
        rel_valid=jnp.zeros(r, bool),
    )


def _relation_key(subject, predicate, obj, valid):
    n_ref = len(REFERENTS) + 1  # +1: NONE sorts first
    key = (subject * len(PREDICATES) + predicate) * n_ref + (obj + 1)
    return jnp.where(valid, key, jnp.iinfo(jnp.int32).max)


def _sorted_relations(subject, predicate, obj, valid, size: int):
    """The first `size` relations in lexicographic order, invalid ones last and zeroed."""
    n = subject.shape[-1]
    if n < size:  # pad to at least `size` slots
        pad = lambda a, v: jnp.concatenate([a, jnp.full(size - n, v, a.dtype)])
        subject, predicate, obj, valid = (
            pad(subject, 0),
            pad(predicate, 0),
            pad(obj, 0),
            pad(valid, False),
        )
    order = jnp.argsort(_relation_key(subject, predicate, obj, valid), stable=True)[:size]
    valid = valid[order]
    keep = lambda a: jnp.where(valid, a[order], 0)
    return keep(subject), keep(predicate), keep(obj), valid


def canonical(graph: SceneGraph) -> SceneGraph:
    """Objects sorted by class id and relations lexicographically; invalid slots last, zeroed.

    jit-friendly (argsorts over the static slot axes). Duplicate classes or relations are
    not merged: `text.parse_node` rejects them, and phi never makes them.
    """
    big = jnp.iinfo(jnp.int32).max
    order = jnp.argsort(jnp.where(graph.obj_valid, graph.obj_class, big), stable=True)
    valid = graph.obj_valid[order]
    keep = lambda a: jnp.where(valid.reshape(valid.shape + (1,) * (a.ndim - 1)), a[order], 0)
    s, p, o, rv = _sorted_relations(
        graph.rel_subject,
        graph.rel_predicate,
        graph.rel_object,
        graph.rel_valid,
        graph.max_relations,
    )
    return replace(
        graph,
        obj_class=keep(graph.obj_class),
        obj_colour=keep(graph.obj_colour),
        obj_size=keep(graph.obj_size),
        obj_box=keep(graph.obj_box),
        obj_valid=valid,
        rel_subject=s,
        rel_predicate=p,
        rel_object=o,
        rel_valid=rv,
    )


def equal(a: SceneGraph, b: SceneGraph) -> bool:
    """Host-side: every field equal (compare canonical graphs for scene equality)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


# ----------------------------------------------------------------------------- geometry


def _quantise(pixels: jax.Array, cam: camera.Camera, bins: int) -> jax.Array:
    """Pixel coordinates [..., 2k] (u, v, u, v, ...) -> int32 bins in [0, bins)."""
    extent = jnp.array([cam.width, cam.height] * (pixels.shape[-1] // 2), jnp.float32)
    return jnp.clip(jnp.floor(pixels / extent * bins), 0, bins - 1).astype(jnp.int32)


def _vertical_extent(rot: jax.Array, half: jax.Array) -> jax.Array:
    """Half height [...] of oriented boxes rot [..., 3, 3], half [..., 3] along world z."""
    return jnp.sum(jnp.abs(rot[..., 2, :]) * half, axis=-1)


def _global_classes(task: task_protocol.Task) -> jax.Array:
    """int32[len(task.classes)]: global class id of each of the task's local class ids."""
    missing = [c for c in task.classes if c not in CLASSES]
    if missing:
        raise ValueError(
            f"task {task.name!r} has classes {missing} outside the vocabulary; a family's "
            "classes join it through vinejax.envs.registry"
        )
    return jnp.array([CLASSES.index(c) for c in task.classes], jnp.int32)


def _referents(ids, classes: jax.Array) -> jax.Array:
    """Local class ids (or NONE) -> global ones."""
    ids = jnp.asarray(ids, jnp.int32)
    return jnp.where(ids >= 0, classes[jnp.maximum(ids, 0)], NONE)


def _geometry(task: task_protocol.Task, obs: jax.Array) -> tuple[dict, dict]:
    """(unpacked obs, per-object geometry with local class ids) of one observation."""
    if obs.shape[-1] != task.obs_dim:
        raise ValueError(
            f"observation of size {obs.shape[-1]} for task {task.name!r}; expected {task.obs_dim}"
        )
    u = task.unpack_obs(obs)
    return u, task.scene_objects(u)


def object_geometry(task, obs: jax.Array) -> dict:
    """World geometry phi sees, per scene object of the task (plug: 7, drawer: 3), from obs
    [OBS_DIM]: class [N] (CLASSES ids), valid [N], centre [N, 3] (box centre), rot [N, 3, 3],
    half [N, 3] (box half extents), rgb [N, 3]."""
    task = registry.get(task)
    _, objs = _geometry(task, obs)
    return {**objs, "class": _global_classes(task)[objs["class"]]}


def phi(task, obs: jax.Array, cfg: GraphConfig = GraphConfig(), cam=None) -> SceneGraph:
    """The canonical scene graph of one observation obs [OBS_DIM] of task (Task, module or name).

    Pure and jit/vmap-friendly: `jax.vmap(functools.partial(phi, plug))(obs [B, OBS_DIM])`.
    cam defaults to `camera.default_camera()` (the scene camera of both tasks).
    """
    task = registry.get(task)
    classes = _global_classes(task)
    cam = camera.default_camera() if cam is None else cam
    u, local = _geometry(task, obs)
    objs = {**local, "class": classes[local["class"]]}
    n = objs["class"].shape[0]
    if n > cfg.max_objects:
        raise ValueError(
            f"task {task.name!r} has {n} objects; GraphConfig.max_objects={cfg.max_objects}"
        )
    cls, valid = objs["class"], objs["valid"]
    parts = [CLASSES.index(c) for c in task.parts]
    is_part = jnp.isin(cls, jnp.array(parts, jnp.int32)) if parts else jnp.zeros(n, bool)

    pixels = camera.project_box(cam, objs["centre"], objs["rot"], objs["half"])  # [N, 4]
    box = _quantise(pixels, cam, cfg.bins)
    palette = jnp.array([rgb for _, rgb in PALETTE], jnp.float32)
    colour = jnp.argmin(jnp.sum((objs["rgb"][:, None] - palette[None]) ** 2, -1), axis=1)
    size = jnp.searchsorted(jnp.array(cfg.size_edges), jnp.sum(objs["half"], -1), side="right")

    tool, _ = robot.forward_kinematics(u["arm_q"])
    tool_px, _ = camera.project(cam, tool)
    gripper_open = jnp.all(u["fingers"] > robot.FINGER_TRAVEL - cfg.open_tol)
    dist = jnp.linalg.norm(objs["centre"] - tool, axis=-1)
    graspable = valid & jnp.isin(cls, jnp.array(GRASPABLE))
    near = graspable & (dist < cfg.held_radius) & ~gripper_open
    held_slot = jnp.argmin(jnp.where(near, dist, jnp.inf))
    held = jnp.where(jnp.any(near), cls[held_slot], NONE)
    is_held = near & (jnp.arange(n) == held_slot)

    bottom = objs["centre"][:, 2] - _vertical_extent(objs["rot"], objs["half"])
    xy = objs["centre"][:, :2]
    on_table = (
        valid
        & ~is_part
        & ~is_held
        & (jnp.abs(bottom) < cfg.table_tol)
        & (xy[:, 0] > task.table_x[0])
        & (xy[:, 0] < task.table_x[1])
        & (xy[:, 1] > task.table_y[0])
        & (xy[:, 1] < task.table_y[1])
    )
    u_centre = (pixels[:, 0] + pixels[:, 2]) / 2
    seen = valid & ~is_part
    left = seen[:, None] & seen[None, :] & (u_centre[:, None] + cfg.left_margin < u_centre[None, :])
    rels = [
        (cls, ON_TABLE, jnp.full(n, NONE), on_table),
        (jnp.full((), GRIPPER), HOLDING, held, held != NONE),
        (jnp.broadcast_to(cls[:, None], (n, n)), LEFT_OF, jnp.broadcast_to(cls, (n, n)), left),
    ] + [
        (_referents(subj, classes), PREDICATES.index(pred), _referents(obj, classes), v)
        for subj, pred, obj, v in task.scene_relations(u, local)
    ]
    if not cfg.blocks:
        rels = [r for r in rels if r[1] != BLOCKS]
    flat = [
        [jnp.broadcast_to(jnp.asarray(x, jnp.int32), jnp.shape(v)).reshape(-1) for x in (s, p, o)]
        + [jnp.asarray(v, bool).reshape(-1)]
        for s, p, o, v in rels
    ]
    s, p, o, rv = (jnp.concatenate([f[i] for f in flat]) for i in range(4))
    s, p, o, rv = _sorted_relations(s, p, o, rv, cfg.max_relations)

    pad = cfg.max_objects - n
    padded = lambda a: jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)])
    graph = SceneGraph(
        obj_class=padded(cls.astype(jnp.int32)),
        obj_colour=padded(colour.astype(jnp.int32)),
        obj_size=padded(size.astype(jnp.int32)),
        obj_box=padded(box),
        obj_valid=padded(valid),
        gripper_xy=_quantise(tool_px, cam, cfg.bins),
        gripper_open=gripper_open,
        held=held.astype(jnp.int32),
        rel_subject=s,
        rel_predicate=p,
        rel_object=o,
        rel_valid=rv,
    )
    return canonical(graph)


def phi_state(task, state: base.EnvState, cfg: GraphConfig = GraphConfig(), cam=None):
    """phi of an EnvState's observation."""
    return phi(task, state.obs, cfg, cam)


# ----------------------------------------------------------------------------- noise


def perturb(key: jax.Array, graph: SceneGraph, cfg: GraphConfig = GraphConfig()) -> SceneGraph:
    """Perception noise (cfg.noise): box coordinates jittered by whole bins, relations dropped.

    A jittered coordinate moves by 1..box_jitter_bins bins either way; boxes stay inside the
    image and keep lo <= hi (the two ends are re-sorted). `gripper holding X` is never
    dropped: it is what the held object says (one detection, not a separate relation), and
    a node that holds X without it does not parse. The result is canonical.
    """
    noise = cfg.noise
    k_hit, k_mag, k_sign, k_drop = jax.random.split(key, 4)
    shape = graph.obj_box.shape
    hit = jax.random.bernoulli(k_hit, noise.box_jitter_prob, shape)
    mag = jax.random.randint(k_mag, shape, 1, noise.box_jitter_bins + 1)
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, shape), 1, -1)
    box = jnp.clip(graph.obj_box + jnp.where(hit, sign * mag, 0), 0, cfg.bins - 1)
    lo, hi = jnp.minimum(box[..., :2], box[..., 2:]), jnp.maximum(box[..., :2], box[..., 2:])
    box = jnp.where(graph.obj_valid[..., None], jnp.concatenate([lo, hi], -1), 0)
    keep = ~jax.random.bernoulli(k_drop, noise.drop_relation_prob, graph.rel_valid.shape)
    keep = keep | (graph.rel_predicate == HOLDING)
    return canonical(replace(graph, obj_box=box, rel_valid=graph.rel_valid & keep))
