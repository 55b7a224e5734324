"""Physics engines: MJX (one jitted program, for accelerators) and MuJoCo C (host threads, for CPUs).

The task code (reset, observe, evaluate, the operators, segmentation) is jitted JAX
over a data record and never knows which engine advanced it. Only three things
differ, and `envs/base.py` routes them here:

    make_data(params, qpos, ctrl)       a fresh data record
    forward(params, data, info)         kinematics of a constructed state (reset)
    physics(params, data, info, ctrl)   one control period of physics substeps

With `mjx` these are `mjx.make_data`, `mjx.forward` and a `fori_loop` of `mjx.step`,
so everything stays inside one XLA program. With `c` the data record is
`KinematicData`: the physics state (qpos, qvel, act, qacc_warmstart, time, ctrl) and
the kinematic arrays the task code reads (body, geom and site poses), shaped as MJX
shapes them. A host call (`vinejax.hostcall`: an XLA FFI custom call into Python,
which, unlike `jax.pure_callback`, leaves the program cacheable) hands a batch of
them to `CEngine`, which steps each environment in MuJoCo C (one `mj_step` call of
all the control period's substeps) on a pool of host threads, one MjModel copy and
MjData per thread. Per-environment model fields (the geometry a configuration or the
hidden variation sets, `base.MODEL_FIELDS`) are written into the thread's model before
each environment's substeps, so one compiled scene serves every configuration, exactly
as the substituted `mjx.Model` does.

Why mj_step per environment rather than `mujoco.rollout`: the task code needs the
poses and the solver's warm start after each control period, which rollout does not
return. `mj_step` releases the GIL; what holds it is the Python around each
environment's step, kept to a few calls (the model fields, the state in and out as one
vector with mj_setState / mj_getState, the poses as one block of MjData): about 6 us
on a 2-core EPYC against the ~250 us of a control period's physics. That, and the
jitted task program running on one core between physics calls (about 40% of a plug
control step at batch 1,024 on 16 Xeon cores), bounds many threads: on 16 cores the
engine steps a plug batch of 1,024 at 0.32-0.55 of raw MuJoCo C, by host
(`bench/results/env_c_16core*.json`). MuJoCo C's poses after `mj_step`
are those its last substep's forward pass computed, the same convention as
`mjx.step`.

Against MuJoCo C's own rollout of the same controls (`bench/engine_parts.py`), a control
step costs more for three reasons besides the task code: the state goes through float32
each period (from rounded positions and velocities the solver iterates about 25% more on
the plug), environments take turns in one MjData instead of running their periods in a
row, and the per-environment Python above.

Divergence: MuJoCo C resets a state whose accelerations blow up (warning
mjWARN_BADQACC) instead of returning NaN; the engine reports such an environment as
unstable and `base.advance` treats it as diverged (failed, last good state kept),
as it does MJX's non-finite states.

Reproducibility: every call writes the whole physics state and every per-environment
model field, and each environment runs single-threaded, so the same inputs give
bit-identical outputs whatever the thread count.
"""

from __future__ import annotations

import concurrent.futures
import copy
import ctypes
import dataclasses
import hashlib
import itertools
import math
import os
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vinejax import hostcall
from vinejax.types import pytree_dataclass

MJX, C = "mjx", "c"
ENGINES = (MJX, C)

# physics state carried between control steps (all of mj_step's inputs that these scenes use)
STATE_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "time", "ctrl")
# poses the task code reads, with MJX's shapes: [n, 3] positions, [n, 4] quats, [n, 3, 3] frames
POSE_FIELDS = (
    "xpos",
    "xquat",
    "xmat",
    "geom_xpos",
    "geom_xmat",
    "site_xpos",
    "site_xmat",
)
# the physics state as one vector (mj_getState / mj_setState): its elements in mjtState
# order, which is STATE_FIELDS' order with time first
_STATE_SPEC = (
    mujoco.mjtState.mjSTATE_TIME
    | mujoco.mjtState.mjSTATE_QPOS
    | mujoco.mjtState.mjSTATE_QVEL
    | mujoco.mjtState.mjSTATE_ACT
    | mujoco.mjtState.mjSTATE_WARMSTART
    | mujoco.mjtState.mjSTATE_CTRL
)
_STATE_ORDER = ("time", "qpos", "qvel", "act", "qacc_warmstart", "ctrl")
assert sorted(_STATE_ORDER) == sorted(STATE_FIELDS)
# MuJoCo's warnings for a state it gave up on (and reset): bad qpos, qvel, qacc, adjacent
_UNSTABLE = slice(int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQACC) + 1)
assert _UNSTABLE.stop - _UNSTABLE.start == 3
# work blocks per thread and call: enough to even out environments of unequal cost
_BLOCKS_PER_THREAD = 8


def default_engine() -> str:
    """`mjx` when JAX sees an accelerator, `c` otherwise."""
    return MJX if jax.default_backend() != "cpu" else C


def check_engine(name: str) -> str:
    if name not in ENGINES:
        raise ValueError(f"unknown engine {name!r}; valid: {', '.join(ENGINES)}")
    return name


@pytree_dataclass
class KinematicData:
    """What the C engine carries per environment: physics state + poses (MJX field names)."""

    time: jax.Array  # float32[]
    qpos: jax.Array  # [nq]
    qvel: jax.Array  # [nv]
    act: jax.Array  # [na]
    qacc_warmstart: jax.Array  # [nv]
    ctrl: jax.Array  # [nu]
    xpos: jax.Array  # [nbody, 3]
    xquat: jax.Array  # [nbody, 4]
    xmat: jax.Array  # [nbody, 3, 3]
    geom_xpos: jax.Array  # [ngeom, 3]
    geom_xmat: jax.Array  # [ngeom, 3, 3]
    site_xpos: jax.Array  # [nsite, 3]
    site_xmat: jax.Array  # [nsite, 3, 3]

    def replace(self, **changes) -> KinematicData:
        """Like mjx.Data.replace, so task code builds states the same way on both engines."""
        return dataclasses.replace(self, **changes)


def _shapes(mj: mujoco.MjModel) -> dict[str, tuple[int, ...]]:
    return {
        "time": (),
        "qpos": (mj.nq,),
        "qvel": (mj.nv,),
        "act": (mj.na,),
        "qacc_warmstart": (mj.nv,),
        "ctrl": (mj.nu,),
        "xpos": (mj.nbody, 3),
        "xquat": (mj.nbody, 4),
        "xmat": (mj.nbody, 3, 3),
        "geom_xpos": (mj.ngeom, 3),
        "geom_xmat": (mj.ngeom, 3, 3),
        "site_xpos": (mj.nsite, 3),
        "site_xmat": (mj.nsite, 3, 3),
    }


class CEngine:
    """MuJoCo C stepping of environment batches for one compiled scene, on host threads.

    A resource holder (thread pool, scratch MjModel/MjData per thread) that sits in
    `EnvParams` as a static field. Engines of one scene (the same compiled model, byte
    for byte) and thread count are interchangeable and compare equal, so a program
    compiled for one serves every `make_params` of that scene: a rollout compiles once
    per process, not once per EnvParams, and later processes load it from the
    persistent cache (the host call's key names the scene, the thread count, the
    substeps and the model fields). threads: worker threads (default: every core this
    process may use).
    """

    def __init__(self, mj: mujoco.MjModel, threads: int | None = None):
        cores = _cores()
        self.threads = max(1, int(threads or len(cores)))
        self.model = mj
        self._identity = (_fingerprint(mj), self.threads)
        self.shapes = _shapes(mj)
        self._scratch = [_scratch(copy.deepcopy(mj)) for _ in range(self.threads)]
        self._pool = None
        if self.threads > 1:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                self.threads, thread_name_prefix="mujoco-c", initializer=_widen, initargs=(cores,)
            )
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"CEngine(threads={self.threads}, nq={self.model.nq}, ngeom={self.model.ngeom})"

    def __eq__(self, other) -> bool:
        return isinstance(other, CEngine) and self._identity == other._identity

    def __hash__(self) -> int:
        return hash(self._identity)

    # -- host side (numpy in, numpy out) -------------------------------------------

    def run(
        self, state: dict, fields: dict, substeps: int, frozen: np.ndarray | None = None
    ) -> tuple[dict, np.ndarray]:
        """Advances a batch: state {STATE_FIELDS: [n, ...]}, fields {model field: [n, ...]}.

        substeps 0 runs mj_forward only (a constructed state's kinematics). frozen: bool[n]
        environments to leave out (finished episodes, whose state the caller keeps); their
        outputs are zeros. Returns (state and poses {name: [n, ...] float32}, unstable bool[n]).
        """
        n = state["qpos"].shape[0]
        layout = self._scratch[0]
        # float64 on both sides of the per-environment copies: one vectorised conversion
        # per batch, and per environment one state vector in, one out and one pose block
        x = np.concatenate(
            [
                np.asarray(state[k], np.float64).reshape(n, c.stop - c.start)
                for k, c in layout.state_columns.items()
            ],
            axis=1,
        )
        fields = {k: np.asarray(v, np.float64) for k, v in fields.items()}
        x_out = np.zeros_like(x)
        poses = np.zeros((n, layout.poses.size))
        unstable = np.zeros(n, bool)
        live = np.arange(n) if frozen is None else np.flatnonzero(~frozen)
        # environments differ several-fold in cost (contacts), so the threads pull small
        # blocks as they go rather than each taking a fixed share; which thread steps an
        # environment does not change its result
        blocks = np.array_split(live, min(len(live), self.threads * _BLOCKS_PER_THREAD) or 1)
        claim = itertools.count()  # next() on it is atomic under the GIL

        def work(k: int) -> None:
            while (j := next(claim)) < len(blocks):
                self._run_block(k, blocks[j], x, fields, substeps, x_out, poses, unstable)

        with self._lock:  # the scratch models and datas are per thread, not per call
            if self._pool is None or len(live) <= 1:
                work(0)
            else:
                list(self._pool.map(work, range(self.threads)))
        out = {k: x_out[:, c] for k, c in layout.state_columns.items()}
        out |= {k: poses[:, c] for k, c in layout.pose_columns.items()}
        out = {k: out[k].reshape((n,) + s).astype(np.float32) for k, s in self.shapes.items()}
        return out, unstable

    def _run_block(self, k, envs, x, fields, substeps, x_out, poses, unstable) -> None:
        scratch = self._scratch[k]
        m, d, gave_up = scratch.model, scratch.data, scratch.gave_up
        model_views = [(getattr(m, name), value) for name, value in fields.items()]
        counted = gave_up.tobytes()
        for i in envs:
            for view, value in model_views:
                view[:] = value[i]
            mujoco.mj_setState(m, d, x[i], _STATE_SPEC)
            if substeps == 0:
                mujoco.mj_forward(m, d)
            else:
                mujoco.mj_step(m, d, substeps)
            # MuJoCo resets an unstable state, steps on and counts a warning: a count that
            # moved is this environment's (read as bytes: a few times cheaper per
            # environment than zeroing and summing the counts), and its result is discarded
            now = gave_up.tobytes()
            unstable[i], counted = now != counted, now
            mujoco.mj_getState(m, d, x_out[i], _STATE_SPEC)
            poses[i] = scratch.poses

    # -- JAX side -------------------------------------------------------------------

    def make_data(self, qpos: jax.Array, ctrl: jax.Array) -> KinematicData:
        zeros = {k: jnp.zeros(s, jnp.float32) for k, s in self.shapes.items()}
        return KinematicData(**{**zeros, "qpos": qpos, "ctrl": ctrl})

    def advance(
        self, data: KinematicData, fields: dict, substeps: int, frozen=False
    ) -> tuple[KinematicData, jax.Array]:
        """(data after `substeps` physics steps, unstable bool[]) for one environment;
        vmaps into one host call for the whole batch. A frozen environment is not stepped
        (its outputs are zeros: the caller keeps its state)."""
        frozen = jnp.asarray(frozen, bool)
        names = sorted(fields)
        key = f"mujoco-c/{self._identity[0][:16]}/{self.threads}/{substeps}/{','.join(names)}"

        def host(*arrays):  # STATE_FIELDS, the model fields by name, frozen
            state = dict(zip(STATE_FIELDS, arrays))
            lead = state["qpos"].shape[:-1]  # vmapped axes, flattened for the engine
            n = math.prod(lead)
            flat = lambda v, s: v.reshape((n,) + s)
            out, unstable = self.run(
                {k: flat(v, self.shapes[k]) for k, v in state.items()},
                {k: flat(v, v.shape[len(lead) :]) for k, v in zip(names, arrays[len(state) :])},
                substeps,
                arrays[-1].reshape(n),
            )
            return [out[k].reshape(lead + s) for k, s in self.shapes.items()] + [
                unstable.reshape(lead)
            ]

        results = hostcall.call(
            key,
            host,
            [jax.ShapeDtypeStruct(s, jnp.float32) for s in self.shapes.values()]
            + [jax.ShapeDtypeStruct((), jnp.bool_)],
            *(getattr(data, k) for k in STATE_FIELDS),
            *(fields[k] for k in names),
            frozen,
        )
        out, unstable = dict(zip(self.shapes, results[:-1])), results[-1]
        return KinematicData(**out), unstable


def _fingerprint(m: mujoco.MjModel) -> str:
    """sha256 of the model's binary (MJB) form: equal for models compiled from one MJCF."""
    buf = np.empty(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    return hashlib.sha256(buf).hexdigest()


@dataclasses.dataclass(frozen=True)
class _Scratch:
    """One thread's MjModel and MjData, and how to read the data in two copies.

    poses: a view of the stretch of MjData's buffer that holds every POSE_FIELDS array
    (MuJoCo lays them out in one block, a few kinematic arrays between them), so an
    environment's poses leave in one copy; pose_columns and state_columns: where each
    field lies in that block and in the _STATE_SPEC vector."""

    model: mujoco.MjModel
    data: mujoco.MjData
    gave_up: np.ndarray  # a view of MjData's counts of the _UNSTABLE warnings
    poses: np.ndarray
    pose_columns: dict
    state_columns: dict


def _scratch(m: mujoco.MjModel) -> _Scratch:
    d = mujoco.MjData(m)
    arrays = {name: getattr(d, name) for name in POSE_FIELDS}
    for name, a in arrays.items():
        assert a.dtype == np.float64 and a.flags.c_contiguous, name
    start = min(a.ctypes.data for a in arrays.values())
    stop = max(a.ctypes.data + a.nbytes for a in arrays.values())
    size = (stop - start) // 8
    needed = sum(a.size for a in arrays.values())
    if size > 4 * needed:  # the poses are not one block of MjData: a MuJoCo we do not know
        raise RuntimeError(f"MjData pose arrays span {size} doubles for {needed} values")
    # a view that does not own its memory: the record keeps d beside it
    poses = np.ctypeslib.as_array((ctypes.c_double * size).from_address(start))
    pose_columns = {}
    for name, a in arrays.items():
        first = (a.ctypes.data - start) // 8
        pose_columns[name] = slice(first, first + a.size)
    state_columns, first = {}, 0
    for name in _STATE_ORDER:
        width = math.prod(_shapes(m)[name])
        state_columns[name] = slice(first, first + width)
        first += width
    assert first == mujoco.mj_stateSize(m, _STATE_SPEC)
    return _Scratch(m, d, d.warning.number[_UNSTABLE], poses, pose_columns, state_columns)


def _cores() -> list[int]:
    """Cores this program may use: those the first configured process had (vinejax.runtime
    pins JAX's own threads to one core on CPUs) or this process's affinity."""
    allowed = os.environ.get("VINEJAX_CPUS")
    if allowed:
        return [int(c) for c in allowed.split(",")]
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def _widen(cores: list[int]) -> None:
    """A worker thread may run on every allowed core (the XLA threads stay pinned)."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(cores))
