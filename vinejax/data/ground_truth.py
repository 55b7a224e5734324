"""Ground-truth success probabilities of plans, measured by simulation, with Wilson intervals.

Two levels (what the value-calibration metrics compare a learned V against):

1. `continuations`: what an ideal value can know at a node. For a configuration and the
   edges done so far (a path prefix), the probability that the scripted operators succeed
   along each continuation, from fresh episodes whose hidden variation (`EnvParams.hidden`)
   and operator noise are drawn as in collection. `path_rates` is the same over whole
   paths and several configurations: the per-path tables of the benchmarks.
2. `from_state` / `from_states`: from stored states of episodes (their actual hidden
   variation, carried in `state.info`), the probability that fresh operators succeed
   along each continuation (`collect.take_over` + `collect.simulate`).

Both count only real episodes: a batch padded to a fixed shape drops its repeats.

A Rate also counts, for each node k of its path, the episodes that reached it before
failing (`reached`): a value read at node k of a demonstration is conditioned on the
episode being alive there, so P(success | node k) = successes / reached[k].
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.data import collect, report
from vinejax.data import operators as ops
from vinejax.envs import base, registry


@dataclasses.dataclass(frozen=True)
class Rate:
    """A measured success probability of one path (or continuation)."""

    path: str
    n: int
    successes: int
    p: float
    ci_low: float
    ci_high: float
    causes: dict  # failures per cause (base.failure_causes order)
    reached: tuple[int, ...] = ()  # [k] episodes alive at node k (k = 0..plan_len); [0] = n

    def as_row(self) -> dict:
        """As a row of `report.path_rows` (what `report.format_table` prints)."""
        row = dataclasses.asdict(self)
        row["success_rate"] = row.pop("p")
        return row


def _rates(names, path_ids, success, cause, cause_names, edges_done, plan_lens) -> list[Rate]:
    """Rates of the paths `names` (plan_lens [P]) from per-episode outcomes; an episode
    is alive at node k when it succeeded or completed at least k edges."""
    rows = report.path_rows(names, path_ids, success, cause, cause_names)
    path_ids, success, edges_done = map(np.asarray, (path_ids, success, edges_done))
    out = []
    for p, r in enumerate(rows):
        hit = path_ids == p
        alive = success[hit, None] | (edges_done[hit, None] >= np.arange(plan_lens[p] + 1))
        out.append(
            Rate(
                r["path"],
                r["n"],
                r["successes"],
                r["success_rate"],
                r["ci_low"],
                r["ci_high"],
                r["causes"],
                tuple(int(a) for a in alive.sum(0)),
            )
        )
    return out


def _run(task, params, schedule: collect.Schedule, key, batch: int):
    """(success, cause, edges_done) of every episode of a schedule, in fixed-size batches."""
    success, cause, edges = [], [], []
    n = len(schedule)
    for b, lo in enumerate(range(0, n, batch)):
        idx = np.arange(lo, lo + batch) % n  # the last batch padded, the repeats dropped
        inputs = schedule.rollout_inputs(jax.random.fold_in(key, b), idx)
        out, _ = collect.rollout(task, params, *inputs, n_steps=params.max_steps)
        keep = slice(0, min(batch, n - lo))
        success.append(np.asarray(out.success)[keep])
        cause.append(np.asarray(out.cause)[keep])
        edges.append(np.asarray(out.edges_done)[keep])
    return np.concatenate(success), np.concatenate(cause), np.concatenate(edges)


def path_rates(task, params, configs, per_path: int, key, batch: int = 256) -> list[Rate]:
    """Level 1 over whole paths: per_path fresh episodes of each path of the configurations
    (names), spread evenly over its configurations and the operator profiles."""
    task = registry.get(task)
    paths = collect.task_paths(task, configs)
    schedule = collect.balanced_schedule(task, per_path * len(paths), configs)
    success, cause, edges = _run(task, params, schedule, key, min(batch, len(schedule)))
    causes = base.failure_causes(task)
    plan_lens = [p.plan_len for p in paths]
    return _rates(schedule.paths, schedule.path_ids, success, cause, causes, edges, plan_lens)


def _starts_with(plan: np.ndarray, plan_len: int, prefix: np.ndarray) -> bool:
    return plan_len >= len(prefix) and np.array_equal(plan[: len(prefix)], prefix)


def continuations(task, params, config, prefix=(), n: int = 64, key=None, batch: int = 256):
    """Level 1: for configuration `config` (name or id) and the edges done so far (prefix:
    (verb, object, target) edges), n fresh episodes of every path of the configuration that
    begins with them. Returns [Rate] named by path; ValueError if no path begins so."""
    task = registry.get(task)
    record = task.config(config)
    prefix = np.asarray(prefix, np.int32).reshape(-1, 3)
    paths = [
        collect.Path(name, (task.config_names.index(record.name),), plan, plan_len)
        for name, (plan, plan_len) in task.paths(record)
        if _starts_with(np.asarray(plan), plan_len, prefix)
    ]
    if not paths:
        raise ValueError(f"no {task.name} path of {record.name!r} begins with {prefix.tolist()}")
    return _path_rates_of(task, params, paths, n, key, batch)


def plan_rates(task, params, config, plans, n: int = 64, key=None, batch: int = 256):
    """Level 1 for any plans of a configuration (each a list of (verb, object, target)
    edges, e.g. a search's plan without its `<done>`): n fresh episodes of each, executed
    by the scripted operators as a path's plan is. Returns [Rate] named "0".."P-1"."""
    task = registry.get(task)
    record = task.config(config)
    cid = task.config_names.index(record.name)
    width = plan_slots(task, config)
    paths = []
    for i, plan in enumerate(plans):
        plan = np.asarray(plan, np.int32).reshape(-1, 3)
        if len(plan) > width:
            raise ValueError(f"plan {i} has {len(plan)} edges; plans hold at most {width}")
        padded = np.zeros((width, 3), np.int32)
        padded[: len(plan)] = plan
        paths.append(collect.Path(str(i), (cid,), padded, len(plan)))
    return _path_rates_of(task, params, paths, n, key, batch)


def plan_slots(task, config) -> int:
    """The most edges a plan of the configuration can hold (its plan array's slots)."""
    task = registry.get(task)
    return np.asarray(task.paths(task.config(config))[0][1][0]).shape[0]


def _path_rates_of(task, params, paths: list, n: int, key, batch: int) -> list[Rate]:
    """n fresh episodes of each collect.Path (one configuration each), profiles cycled."""
    i = np.arange(n * len(paths))
    path_ids = (i % len(paths)).astype(np.int32)
    schedule = collect.Schedule(
        config_ids=np.full(len(i), paths[0].config_ids[0], np.int32),
        profile_ids=((i // len(paths)) % len(ops.PROFILE_NAMES)).astype(np.int32),
        plans=np.stack([paths[p].plan for p in path_ids]),
        plan_lens=np.array([paths[p].plan_len for p in path_ids], np.int32),
        path_ids=path_ids,
        paths=tuple(p.name for p in paths),
    )
    key = jax.random.key(0) if key is None else key
    success, cause, edges = _run(task, params, schedule, key, min(batch, len(schedule)))
    causes = base.failure_causes(task)
    plan_lens = [p.plan_len for p in paths]
    return _rates(schedule.paths, path_ids, success, cause, causes, edges, plan_lens)


def from_state(task, params, state: base.EnvState, plans, plan_lens, n: int, key) -> list[Rate]:
    """Level 2: n episodes per continuation plan (plans [P, K, 3], plan_lens [P]) from one
    environment's stored, unfinished state, each with a fresh operator (profiles cycled,
    noise from key); the hidden variation is the state's own. Rates named "0".."P-1"."""
    one = jax.tree.map(lambda a: jnp.asarray(a)[None], state)
    plans, plan_lens = np.asarray(plans, np.int32), np.asarray(plan_lens, np.int32)
    return from_states(task, params, one, plans[None], plan_lens[None], n, key[None])[0]


# fresh operators taking over stored states (one program per shape, shared by every call)
_take_over = jax.jit(jax.vmap(collect.take_over, in_axes=(None, 0, 0, 0, 0, 0)))


def from_states(task, params, states: base.EnvState, plans, plan_lens, n: int, keys, batch=256):
    """`from_state` of E states at once: states [E], plans [E, P, K, 3] and plan_lens [E, P]
    (the continuations of each), keys [E] (one per state), run in batches of `batch`
    episodes. Returns [E][P] Rates named "0".."P-1". State e's episodes draw their noise
    from keys[e] alone, so its Rates are `from_state`'s whatever the other states."""
    task = registry.get(task)
    plans, plan_lens = np.asarray(plans, np.int32), np.asarray(plan_lens, np.int32)
    e, p = plan_lens.shape
    if plans.shape[:2] != (e, p) or len(keys) != e or jax.tree.leaves(states)[0].shape[0] != e:
        raise ValueError(
            f"states, keys ({len(keys)}), plans {plans.shape} and plan_lens {plan_lens.shape} "
            "disagree on the number of states or paths"
        )
    if np.asarray(states.done).any():
        raise ValueError("from_states needs states whose episodes are not over")
    total = e * p * n
    job = np.arange(total)
    source, path, rep = job // (p * n), (job // n) % p, job % n
    job_keys = jax.vmap(lambda k: jax.random.split(k, p * n))(keys).reshape(total)
    profiles = rep % len(ops.PROFILE_NAMES)
    size = min(batch, total)
    success, cause, edges = [], [], []
    for lo in range(0, total, size):
        idx = np.arange(lo, lo + size) % total  # the last batch padded, the repeats dropped
        take = jnp.asarray(source[idx])
        copies = jax.tree.map(lambda a, take=take: a[take], states)
        state, op = _take_over(
            params,
            copies,
            job_keys[idx],
            ops.profile_batch(jnp.asarray(profiles[idx], jnp.int32)),
            jnp.asarray(plans[source[idx], path[idx]]),
            jnp.asarray(plan_lens[source[idx], path[idx]]),
        )
        out, _ = collect.simulate(task, params, state, op, params.max_steps)
        keep = slice(0, min(size, total - lo))
        success.append(np.asarray(out.success)[keep])
        cause.append(np.asarray(out.cause)[keep])
        edges.append(np.asarray(out.edges_done)[keep])
    success, cause, edges = map(np.concatenate, (success, cause, edges))
    names = tuple(str(i) for i in range(p))
    causes = base.failure_causes(task)
    rates = []
    for i in range(e):
        mine = source == i
        rates.append(
            _rates(names, path[mine], success[mine], cause[mine], causes, edges[mine], plan_lens[i])
        )
    return rates
