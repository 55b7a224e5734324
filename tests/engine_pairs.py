"""Paired MJX / MuJoCo C rollouts of one schedule (same seeds, configurations, operator noise).

Shared by tests/test_engines_plug.py and tests/test_engines_drawer.py: each compiles one
MJX rollout (minutes on a CPU) and the same rollout on the C engine (seconds).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from vinejax import runtime
from vinejax.data import collect, datasets, segment


@dataclasses.dataclass(frozen=True)
class Run:
    outcome: collect.Outcome
    traj: collect.Trajectory
    record: datasets.EpisodeRecord
    seg: segment.Segmentation


@dataclasses.dataclass(frozen=True)
class Pair:
    schedule: collect.Schedule
    mjx: Run
    c: Run


def run(task, params, schedule: collect.Schedule, key, compiler_options=None) -> Run:
    args = schedule.rollout_inputs(key)
    lowered = collect.rollout.lower(task, params, *args, n_steps=params.max_steps, record=True)
    outcome, traj = lowered.compile(compiler_options)(params, *args)
    record = datasets.episodes_from_rollout(task, traj, outcome, schedule.meta())
    seg = segment.segment_batch(task, traj.obs, traj.action, traj.done, outcome.success)
    return Run(jax.tree.map(np.asarray, outcome), jax.tree.map(np.asarray, traj), record, seg)


def pair(task, n: int, configs, key=jax.random.key(0), hidden=None) -> Pair:
    """hidden: fixed hidden variation (make_params' hidden) for both engines."""
    schedule = collect.balanced_schedule(task, n, configs)
    c = run(task, task.make_params(engine="c", threads=1, hidden=hidden), schedule, key)
    mjx_params = task.make_params(engine="mjx", hidden=hidden)
    mjx = run(task, mjx_params, schedule, key, runtime.MJX_COMPILER_OPTIONS)
    return Pair(schedule, mjx, c)


def layout(record: datasets.EpisodeRecord) -> dict:
    """{group/key: (dtype, shape without the episode or frame axis)}."""
    return {k: (str(v.dtype), v.shape[1:]) for k, v in datasets.named_arrays(record).items()}


def assert_same_edges(p: Pair) -> None:
    np.testing.assert_array_equal(np.asarray(p.mjx.seg.n_edges), np.asarray(p.c.seg.n_edges))
    np.testing.assert_array_equal(np.asarray(p.mjx.seg.edge), np.asarray(p.c.seg.edge))


def assert_same_layout(p: Pair) -> None:
    """Dataset records, outcomes and trajectories: the same keys, dtypes and shapes."""
    assert layout(p.mjx.record) == layout(p.c.record)
    for tree_m, tree_c in ((p.mjx.outcome, p.c.outcome), (p.mjx.traj, p.c.traj)):
        for a, b in zip(jax.tree.leaves(tree_m), jax.tree.leaves(tree_c), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape


def max_position_gap(unpack, a_obs, b_obs, frames: int, objects) -> float:
    """Largest |p_mjx - p_c| (m) of the objects' positions over the first `frames` frames."""
    pa = np.asarray(unpack(a_obs[:frames])["pos"])[:, objects]
    pb = np.asarray(unpack(b_obs[:frames])["pos"])[:, objects]
    return float(np.max(np.linalg.norm(pa - pb, axis=-1)))
