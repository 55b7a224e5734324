"""Demonstrations to a dataset: rollout -> segmentation -> nodes and edges -> shards.

`collect_dataset` runs a `collect.Schedule` batch by batch on either engine (one shard
per batch, `datasets.DatasetWriter`), on one device or split over a mesh, with a
progress line. The simulation itself is `collect.rollout`; this module only strings
the stages together and keeps time.
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import parallel
from vinejax.data import collect, datasets
from vinejax.data import operators as ops
from vinejax.envs import base, engine


def _progress(done: int, total: int, start: float, stream) -> None:
    if stream is None:
        return
    frac = done / total
    rate = done / max(time.perf_counter() - start, 1e-9)
    bar = "#" * int(30 * frac)
    stream.write(f"\r[{bar:30}] {done}/{total} episodes  {rate:7.1f} episodes/s")
    stream.write("\n" if done >= total else "")
    stream.flush()


def collect_dataset(
    task,
    schedule: collect.Schedule,
    out,
    key: jax.Array,
    batch_size: int = 256,
    params: base.EnvParams | None = None,
    n_steps: int | None = None,
    mesh=None,
    cfg=None,
    progress=sys.stderr,
    info: dict | None = None,
) -> dict:
    """Runs a schedule batch by batch (rollout -> segment -> nodes/edges) into a dataset
    directory `out` (`datasets.DatasetWriter`, one shard per batch). Returns timings and the
    batch layout. params: default `task.make_params(engine=engine.default_engine())`.
    mesh: split each batch over its "data" axis (`collect.sharded_rollout`).

    Every batch has the same shape (the last is padded with repeats that are not kept), so
    everything compiles once; the first batch's time includes that compile.
    """
    params = task.make_params(engine=engine.default_engine()) if params is None else params
    n_steps = params.max_steps if n_steps is None else n_steps
    cfg = datasets.DatasetConfig() if cfg is None else cfg
    n = len(schedule)
    batch_size = min(batch_size, n) if mesh is None else batch_size
    layout = None
    if mesh is not None:
        layout = parallel.batch_layout(mesh, global_batch=batch_size)
        params = parallel.replicate(params, mesh)
    info = dict(info or {})
    info.update(
        paths=list(schedule.paths),
        configs=list(task.CONFIG_NAMES),
        profiles=list(ops.PROFILE_NAMES),
        n_steps=n_steps,
        batch_size=batch_size,
        engine=params.engine,
    )
    times, start = [], time.perf_counter()
    with datasets.DatasetWriter(out, task.NAME, info, overwrite=True) as writer:
        for b, lo in enumerate(range(0, n, batch_size)):
            t0 = time.perf_counter()
            hi = min(lo + batch_size, n)
            idx = np.arange(lo, lo + batch_size) % n  # pad the last batch with repeats
            args = (
                jax.random.split(jax.random.fold_in(key, b), batch_size),
                jnp.asarray(schedule.config_ids[idx]),
                jnp.asarray(schedule.profile_ids[idx]),
                jnp.asarray(schedule.plans[idx]),
                jnp.asarray(schedule.plan_lens[idx]),
            )
            if mesh is None:
                outcome, traj = collect.rollout(task, params, *args, n_steps=n_steps, record=True)
            else:
                outcome, traj = collect.sharded_rollout(
                    task, params, *args, n_steps=n_steps, record=True, mesh=mesh
                )
            meta = {
                "config_id": schedule.config_ids[idx],
                "profile_id": schedule.profile_ids[idx],
                "path_id": schedule.path_ids[idx],
                "plan": schedule.plans[idx],
                "plan_len": schedule.plan_lens[idx],
            }
            record = datasets.episodes_from_rollout(task, traj, outcome, meta, cfg)
            record = datasets.take_episodes(record, np.arange(hi - lo))
            writer.add(record)
            times.append(time.perf_counter() - t0)
            _progress(hi, n, start, progress)
    steady = times[1:] or times
    steady_episodes = batch_size * len(steady)
    return {
        "episodes": n,
        "engine": params.engine,
        "batches": len(times),
        "batch_size": batch_size,
        "per_device": layout.per_device if layout else batch_size,
        "devices": layout.n_devices if layout else 1,
        "wall_s": float(sum(times)),
        "first_batch_s": float(times[0]),
        "episodes_per_s": float(steady_episodes / sum(steady)),
    }
