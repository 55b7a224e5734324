"""Vectorised simulation: operators drive environments, physics decides the outcome.

`rollout` is one jitted program: a loop over control steps of a vmapped
(operator act -> env step) over episodes that ends when the last episode does. With
`record=True` it also fills [B, T, ...] trajectory buffers (what datasets are cut
from); without, it keeps only the outcome (what success statistics need), so memory
stays flat for very large batches.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.data import operators as ops
from vinejax.envs import base, registry
from vinejax.types import pytree_dataclass, replace


@pytree_dataclass
class Outcome:
    success: jax.Array  # bool[B]
    failure: jax.Array  # bool[B]
    steps: jax.Array  # int32[B] control steps until done (or the horizon)
    failure_cause: jax.Array  # bool[B, n_causes] at the end, columns base.failure_causes(task)
    cause: jax.Array  # int32[B] the one cause that ended a failed episode (-1: none)
    edges_done: jax.Array  # int32[B] plan edges the operator completed


@pytree_dataclass
class Trajectory:
    obs: jax.Array  # [B, T, obs_dim] observation before the action
    action: jax.Array  # [B, T, 7]
    edge: jax.Array  # int32[B, T] plan edge the operator was executing
    done: jax.Array  # bool[B, T] episode finished at or before this step
    success: jax.Array  # bool[B, T]
    failure: jax.Array  # bool[B, T]


def take_over(params, state, key, profile, plan, plan_len):
    """(state, operator): a fresh operator (noise from key) starts plan [K, 3] from one
    environment's state, its time limit counted from here. vmap for a batch."""
    op = ops.init(key, profile, plan, plan_len, ops.view_of(state.data, state.info))
    # the time limit follows the plan and the operator's pace, never a fixed horizon
    limit = jnp.minimum(ops.step_limit(op, params.sim.ctrl_dt), params.max_steps)
    return replace(
        state, step=jnp.zeros_like(state.step), info={**state.info, "step_limit": limit}
    ), op


def reset_of(task, params, key, config_id) -> base.EnvState:
    """The state an episode of rollout key `key` starts from (what `rollout` resets to)."""
    return task.reset(params, jax.random.split(key)[0], config_id)


def _start(task, params, key, config_id, profile, plan, plan_len):
    k_op = jax.random.split(key)[1]
    return take_over(params, reset_of(task, params, key, config_id), k_op, profile, plan, plan_len)


def _tick(task, params, state, op):
    new_op, action = ops.act(task, op, ops.view_of(state.data, state.info), params.sim.ctrl_dt)
    # a finished episode's operator stops too, so its record does not depend on batch mates
    new_op = jax.tree.map(lambda a, b: jnp.where(state.done, a, b), op, new_op)
    return task.step(params, state, action), new_op, action


def _outcome(state, op) -> Outcome:
    cause = state.info["cause"]
    n = state.info["failure_cause"].shape[-1]
    common = jnp.stack([cause == n, cause == n + 1], axis=-1)  # timeout, diverged
    return Outcome(
        success=state.success,
        failure=state.failure,
        steps=state.step,
        failure_cause=jnp.concatenate([state.info["failure_cause"], common], axis=-1),
        cause=cause,
        edges_done=jnp.minimum(op.edge, op.plan_len),
    )


def _task_first(program):
    """`program` (jitted, task its static first argument) taking a Task, module or name;
    `.lower` too."""

    @functools.wraps(program)
    def call(task, *args, **kwargs):
        return program(registry.get(task), *args, **kwargs)

    call.lower = lambda task, *args, **kwargs: program.lower(registry.get(task), *args, **kwargs)
    return call


@_task_first
@functools.partial(jax.jit, static_argnames=("task", "n_steps", "record"))
def rollout(
    task,
    params: base.EnvParams,
    keys,
    config_ids,
    profile_ids,
    plans,
    plan_lens,
    n_steps: int,
    record: bool = False,
):
    """Runs B episodes in lock-step for up to n_steps control steps.

    task: a Task, task module or name; keys: [B] PRNG keys; config_ids: int32[B];
    profile_ids: int32[B] into operators.PROFILE_NAMES; plans: int32[B, K, 3];
    plan_lens: int32[B]. Returns (Outcome, Trajectory or None). Without `record`
    the loop stops as soon as every episode is done.
    """
    profiles = ops.profile_batch(profile_ids)
    start = jax.vmap(functools.partial(_start, task, params))
    state, op = start(keys, config_ids, profiles, plans, plan_lens)
    return simulate(task, params, state, op, n_steps, record)


def run_episodes(task, params, state, op, n_steps):
    """(state [B], operator [B]) after up to n_steps control steps, or sooner once every
    episode is done: `simulate`'s loop without the outcome. n_steps may be traced, so one
    program serves any number of steps (benchmarks continue episodes in chunks)."""
    tick = jax.vmap(functools.partial(_tick, registry.get(task), params))

    def running(carry):
        return (carry[0] < n_steps) & ~jnp.all(carry[1].done)

    def step(carry):
        t, state, op = carry
        state, op, _ = tick(state, op)
        return t + 1, state, op

    _, state, op = jax.lax.while_loop(running, step, (jnp.zeros((), jnp.int32), state, op))
    return state, op


@_task_first
@functools.partial(jax.jit, static_argnames=("task", "n_steps", "record"))
def simulate(task, params, state, op, n_steps: int, record: bool = False):
    """Continues B episodes from (state [B], operator state [B]) for up to n_steps.

    The body of `rollout`, for episodes that start from a constructed state.
    Returns (Outcome, Trajectory or None).
    """
    tick = jax.vmap(functools.partial(_tick, task, params))

    def running(carry):
        t, state = carry[0], carry[1]
        return (t < n_steps) & ~jnp.all(state.done)

    if not record:
        state, op = run_episodes(task, params, state, op, n_steps)
        return _outcome(state, op), None

    # record into [B, T, ...] buffers; the loop still ends when every episode has
    b = state.done.shape[0]
    frame = lambda state, op, action, nxt: Trajectory(
        state.obs, action, op.edge, nxt.done, nxt.success, nxt.failure
    )
    empty = jax.eval_shape(lambda: frame(state, op, jnp.zeros((b, 7)), state))
    bufs = jax.tree.map(lambda x: jnp.zeros((b, n_steps) + x.shape[1:], x.dtype), empty)

    def step(carry):
        t, state, op, bufs = carry
        nxt, new_op, action = tick(state, op)
        bufs = jax.tree.map(lambda buf, x: buf.at[:, t].set(x), bufs, frame(state, op, action, nxt))
        return t + 1, nxt, new_op, bufs

    t, state, op, bufs = jax.lax.while_loop(
        running, step, (jnp.zeros((), jnp.int32), state, op, bufs)
    )
    # frames after the loop ended (every episode done) hold the final, absorbing state
    last = jnp.maximum(t - 1, 0)
    after = (jnp.arange(n_steps) >= t)[None, :]
    final = Trajectory(
        state.obs, bufs.action[:, last], op.edge, state.done, state.success, state.failure
    )
    traj = jax.tree.map(
        lambda buf, x: jnp.where(
            after.reshape(after.shape + (1,) * (buf.ndim - 2)), x[:, None], buf
        ),
        bufs,
        final,
    )
    return _outcome(state, op), traj


def sharded_rollout(
    task,
    params,
    keys,
    config_ids,
    profile_ids,
    plans,
    plan_lens,
    n_steps: int,
    record: bool = False,
    *,
    mesh=None,
):
    """`rollout` with its episodes split over the "data" axis of `mesh`.

    Same arguments and results as `rollout` (episode arrays [B] lead every input and
    output); mesh=None means `parallel.make_mesh()` over all devices. B must split over
    the data axis. Each device runs `rollout` on its B / n episodes. Pass env params
    already `parallel.replicate`d to skip copying them on every call.

    Without `record`, `rollout` stops once every episode of its batch is done, so each
    device stops when its own slice is; done environments and their operators are
    absorbing, so outcomes agree with one batch.
    """
    from vinejax import parallel

    mesh = parallel.make_mesh() if mesh is None else mesh
    episodes = parallel.shard_batch((keys, config_ids, profile_ids, plans, plan_lens), mesh)
    program = _sharded_rollout_program(registry.get(task), n_steps, record, mesh)
    return program(parallel.replicate(params, mesh), *episodes)


@functools.cache
def _sharded_rollout_program(task, n_steps: int, record: bool, mesh):
    from vinejax import parallel

    local = lambda params, *episodes: rollout(task, params, *episodes, n_steps, record)
    return parallel.sharded_jit(local, mesh, replicated=1, sharded=5)


# ----------------------------------------------------------------------------- schedules


@dataclasses.dataclass(frozen=True)
class Path:
    """A way to do a task: a plug strip size and charger order, or a drawer distractor and
    strategy; the configurations it applies to and its plan."""

    name: str  # "3s/small>round>rectangular", "box/push"
    config_ids: tuple[int, ...]
    plan: np.ndarray  # int32[MAX_EDGES, 3]
    plan_len: int


def task_paths(task, configs=None) -> list[Path]:
    """Every admissible path of a task over configurations (names; default: the seen ones):
    the task's `paths` of each, merged by name."""
    task = registry.get(task)
    configs = task.seen if configs is None else tuple(configs)
    found: dict[str, tuple[list[int], object]] = {}
    for c in configs:
        record = task.config(c)
        for name, plan in task.paths(record):
            found.setdefault(name, ([], plan))[0].append(task.config_names.index(record.name))
    return [
        Path(name, tuple(cids), np.asarray(plan[0], np.int32), int(plan[1]))
        for name, (cids, plan) in found.items()
    ]


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Per-episode inputs of `rollout`, balanced over paths, and the path of each episode."""

    config_ids: np.ndarray  # int32[N]
    profile_ids: np.ndarray  # int32[N]
    plans: np.ndarray  # int32[N, MAX_EDGES, 3]
    plan_lens: np.ndarray  # int32[N]
    path_ids: np.ndarray  # int32[N] into paths
    paths: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.path_ids)

    def slice(self, lo: int, hi: int) -> Schedule:
        cut = lambda a: a[lo:hi]
        return dataclasses.replace(
            self,
            config_ids=cut(self.config_ids),
            profile_ids=cut(self.profile_ids),
            plans=cut(self.plans),
            plan_lens=cut(self.plan_lens),
            path_ids=cut(self.path_ids),
        )

    def meta(self, idx=None) -> dict:
        """The per-episode facts `datasets.episodes_from_rollout` stores, for episodes idx
        (default: all)."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx)
        return {
            "config_id": self.config_ids[idx],
            "profile_id": self.profile_ids[idx],
            "path_id": self.path_ids[idx],
            "plan": self.plans[idx],
            "plan_len": self.plan_lens[idx],
        }

    def rollout_inputs(self, key: jax.Array, idx=None) -> tuple[jax.Array, ...]:
        """`rollout`'s per-episode arguments for episodes idx (default: all): (keys,
        config_ids, profile_ids, plans, plan_lens), keys split from `key`."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx)
        return (
            jax.random.split(key, len(idx)),
            jnp.asarray(self.config_ids[idx]),
            jnp.asarray(self.profile_ids[idx]),
            jnp.asarray(self.plans[idx]),
            jnp.asarray(self.plan_lens[idx]),
        )


def balanced_schedule(task, n_episodes: int, configs=None) -> Schedule:
    """n_episodes spread evenly over the task's paths (`task_paths`), and within a path
    evenly over its configurations and the operator profiles at any n: configurations
    cycle fastest, profiles too, shifted by one after each common period, so that every
    (configuration, profile) pair comes up once in each C x P episodes of the path."""
    paths = task_paths(task, configs)
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be positive, got {n_episodes}")
    i = np.arange(n_episodes)
    path_ids = (i % len(paths)).astype(np.int32)
    j = i // len(paths)  # the episode's index within its path
    n_prof = len(ops.PROFILE_NAMES)
    n_cfg = np.array([len(paths[p].config_ids) for p in path_ids])
    period = np.lcm(n_cfg, n_prof)
    config_ids = np.array(
        [paths[p].config_ids[jj % len(paths[p].config_ids)] for p, jj in zip(path_ids, j)],
        np.int32,
    )
    profile_ids = ((j % n_prof + j // period) % n_prof).astype(np.int32)
    return Schedule(
        config_ids=config_ids,
        profile_ids=profile_ids,
        plans=np.stack([paths[p].plan for p in path_ids]),
        plan_lens=np.array([paths[p].plan_len for p in path_ids], np.int32),
        path_ids=path_ids,
        paths=tuple(p.name for p in paths),
    )
