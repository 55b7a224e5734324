"""Is System 2 training reproducible on this machine? Two uninterrupted runs and one
interrupted and resumed, of one config on one dataset, compared leaf by leaf.

On a CPU all three are bit-identical (and `test_system2` holds resumption to that). On a
GPU, operations whose floating-point sums run in no fixed order (atomic scatter-adds)
make even two uninterrupted runs differ: the embedding's gradient did (64 of 74 leaves at
a0ea39e), and `nn.apply_embed` now takes it as a one-hot matmul. XLA's
`--xla_gpu_deterministic_ops=true` (in XLA_FLAGS) is the general remedy, but it made the
loss itself wrong there: run with it only to compare. Each row: the leaves of the
training state, which differ between the two uninterrupted runs and between the first
and the resumed one, the largest absolute difference, and each run's seconds (the first
holds the compiles).

    python bench/train_determinism.py --data runs/demo/drawer --out bench/results/train_determinism.json
    XLA_FLAGS=--xla_gpu_deterministic_ops=true python bench/train_determinism.py --data ... --out ...
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from common import run_info, write_result

from vinejax import runtime
from vinejax.data import datasets
from vinejax.system2 import losses
from vinejax.system2 import model as M
from vinejax.system2 import training as T

MODELS = {"tiny": M.TINY, "small": M.SMALL}


def _leaves(run: Path, cfg: T.TrainConfig) -> dict[str, np.ndarray]:
    state, _ = T.load(run / T.CHECKPOINT, cfg)
    flat, _ = jax.tree_util.tree_flatten_with_path(state)
    return {jax.tree_util.keystr(path): np.asarray(x) for path, x in flat}


def _compare(a: dict, b: dict) -> tuple[list[str], float]:
    """The leaves that differ (by path) and the largest absolute difference."""
    differ = [k for k in a if not np.array_equal(a[k], b[k])]
    gap = max(float(np.max(np.abs(a[k].astype(np.float64) - b[k]))) for k in a if a[k].size)
    return differ, gap


def row(ds, model: str, steps: int, stop_at: int, batch: int) -> dict:
    cfg = T.TrainConfig(
        model=MODELS[model],
        steps=steps,
        batch_size=batch,
        warmup=min(10, steps // 2),
        log_every=max(1, steps // 4),
        eval_every=steps,
        save_every=max(1, steps // 4),
    )
    data = T.prepare_data(ds, cfg)  # the split and tables do not depend on the model
    longest = max(losses.history_len(data.train), losses.history_len(data.val))
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, max_len=longest))
    seconds = {}
    with tempfile.TemporaryDirectory(prefix="vinejax-bench-determinism-") as tmp:
        runs = {name: Path(tmp) / name for name in ("first", "second", "resumed")}
        for name in ("first", "second"):
            t = time.perf_counter()
            T.train(cfg, data, runs[name], progress=None)
            seconds[name] = time.perf_counter() - t
        T.train(cfg, data, runs["resumed"], progress=None, stop_at=stop_at)
        T.train(cfg, data, runs["resumed"], resume=True, progress=None)
        first, second, resumed = (_leaves(runs[n], cfg) for n in ("first", "second", "resumed"))
    twice, twice_gap = _compare(first, second)
    again, again_gap = _compare(first, resumed)
    return {
        "model": model,
        "steps": steps,
        "stop_at": stop_at,
        "batch": batch,
        "leaves": len(first),
        "differ_run_twice": len(twice),
        "differ_run_twice_leaves": twice,
        "max_abs_run_twice": twice_gap,
        "differ_resumed": len(again),
        "differ_resumed_leaves": again,
        "max_abs_resumed": again_gap,
        "first_run_s": seconds["first"],
        "second_run_s": seconds["second"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a collected dataset")
    ap.add_argument("--models", default="tiny,small", help=f"of {', '.join(MODELS)}")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--stop-at", type=int, default=7, help="the interrupted run's last step")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--out", default="bench/results/train_determinism.json")
    args = ap.parse_args(argv)
    runtime.configure(pin_cpu=False)
    ds = datasets.load(args.data)
    result = {**run_info(), "dataset": str(args.data), "rows": []}
    print(f"{'model':>6} {'steps':>5} {'leaves':>6} {'twice':>6} {'resumed':>7} {'max |diff|':>10}")
    for model in args.models.split(","):
        r = row(ds, model, args.steps, args.stop_at, args.batch)
        result["rows"].append(r)
        gap = max(r["max_abs_run_twice"], r["max_abs_resumed"])
        print(
            f"{model:>6} {r['steps']:>5} {r['leaves']:>6} {r['differ_run_twice']:>6} "
            f"{r['differ_resumed']:>7} {gap:>10.3g}"
        )
        write_result(args.out, result)
    write_result(args.out, result, complete=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
