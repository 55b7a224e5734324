"""Dataset collection on the C engine, one lane against several.

What is timed is `pipeline.collect_dataset` itself (rollout -> segment -> nodes/edges ->
shards), the same schedule, key and batch for every lane count, each run into its own
temporary directory. Runs alternate within a repeat, and the order flips from one repeat
to the next (1 2, 2 1, ...), so the machine's drift falls on both sides alike. A run's
rate is its steady rate (`collect_dataset`'s episodes_per_s: the batches after the first
`lanes`, which hold the compiles and warm-ups), so `--episodes` must be more batches
than the most lanes. `speedup` is the median over repeats of each repeat's rate against
the first lane count's in the same repeat. Every run's shards' sha256 are
kept: `same_dataset` says whether they equal the first lane count's, byte for byte.

    python bench/collect.py --task plug --episodes 4096 --batch 1024 --lanes 1,2
    python bench/collect.py --quick                    # a smoke test
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import jax
import numpy as np
from common import run_info, write_result

from vinejax import runtime
from vinejax.data import collect, datasets, pipeline
from vinejax.envs import engine, registry


def collect_once(task, schedule, params, args, lanes: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="vinejax-bench-collect-") as tmp:
        timing = pipeline.collect_dataset(
            task,
            schedule,
            Path(tmp) / "data",
            jax.random.key(args.seed),
            args.batch,
            params=params,
            progress=None,
            lanes=lanes,
        )
        shards = datasets.read_manifest(Path(tmp) / "data")["shards"]  # sha256 as written
        return {**timing, "shards_sha256": [shard["sha256"] for shard in shards]}


def bench(args) -> None:
    cores = engine._cores()
    result = {
        **run_info("mujoco", seeds={"collection": args.seed}),
        "engine": "c",
        "cores": len(cores),
        "xla_cores": len(os.sched_getaffinity(0)),
        "protocol": __doc__.split("\n\n")[1].replace("\n", " "),
        "episodes": args.episodes,
        "batch_size": args.batch,
        "lanes": args.lanes,
        "rows": [],
        "summary": [],
    }
    print(f"{'task':8} {'lanes':>5} {'repeat':>6} {'episodes/s':>11} {'wall s':>8} {'same':>5}")
    for name in args.tasks:
        task = registry.get(name)
        schedule = collect.balanced_schedule(task, args.episodes)
        params = task.make_params(engine=engine.C, threads=args.threads)
        rows = []
        for r in range(args.repeats):
            for lanes in args.lanes if r % 2 == 0 else args.lanes[::-1]:
                row = {
                    "task": name,
                    "repeat": r,
                    **collect_once(task, schedule, params, args, lanes),
                }
                row["threads"] = params.c_engine.threads
                rows.append(row)
                base = next((x for x in rows if x["lanes"] == args.lanes[0]), None)
                row["same_dataset"] = base is None or row["shards_sha256"] == base["shards_sha256"]
                print(
                    f"{name:8} {lanes:>5} {r:>6} {row['episodes_per_s']:>11.2f} "
                    f"{row['wall_s']:>8.1f} {str(row['same_dataset']):>5}",
                    flush=True,
                )
                result["rows"].append(row)
                write_result(args.out, result)
        rate = {(x["lanes"], x["repeat"]): x["episodes_per_s"] for x in rows}
        for lanes in args.lanes:
            ratios = [rate[lanes, r] / rate[args.lanes[0], r] for r in range(args.repeats)]
            result["summary"].append(
                {
                    "task": name,
                    "lanes": lanes,
                    "episodes_per_s_median": float(
                        np.median([rate[lanes, r] for r in range(args.repeats)])
                    ),
                    "speedup": float(np.median(ratios)),
                    "speedup_per_repeat": ratios,
                    "same_dataset": all(x["same_dataset"] for x in rows if x["lanes"] == lanes),
                }
            )
            s = result["summary"][-1]
            print(
                f"   {name} lanes {lanes}: {s['speedup']:.2f}x lanes {args.lanes[0]} "
                f"(per repeat {', '.join(f'{q:.2f}' for q in ratios)})",
                flush=True,
            )
        write_result(args.out, result)
    write_result(args.out, result, complete=True)
    print(f"wrote {args.out}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="all", choices=("plug", "drawer", "all"))
    ap.add_argument("--episodes", type=int, default=4096)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--lanes", default="1,2", help="lane counts; the first is the reference")
    ap.add_argument(
        "--threads", type=int, default=None, help="C engine threads (default: every core)"
    )
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.batch, args.lanes, args.repeats = 12, 4, "1,2", 2
    try:
        args.lanes = [int(x) for x in args.lanes.split(",") if x]
    except ValueError:
        ap.error(f"bad --lanes {args.lanes!r}: comma-separated positive integers")
    if not args.lanes or min(args.lanes) < 1:
        ap.error(f"bad --lanes {args.lanes}: positive integers")
    for flag in ("episodes", "batch", "repeats", "threads"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            ap.error(f"bad --{flag} {value}: expected 1 or more")
    if args.episodes <= max(args.lanes) * args.batch:
        ap.error(
            f"--episodes {args.episodes}: expected more than {max(args.lanes)} batches of "
            f"{args.batch} (the first `lanes` hold the compiles; the rate is the later ones')"
        )
    args.tasks = ("plug", "drawer") if args.task == "all" else (args.task,)
    args.out = args.out or f"bench/results/collect_lanes{'_quick' if args.quick else ''}.json"
    runtime.configure()
    bench(args)


if __name__ == "__main__":
    main()
