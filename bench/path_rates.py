"""Per-path success of the scripted operators, with Wilson intervals and failure causes.

For each task family and split (seen / unseen configurations), a balanced schedule over
every path (`collect.task_paths`), spread evenly over the path's configurations and the
operator profiles, runs `--per-path` episodes per path through `collect.rollout` (no
recording) on the chosen engine. Each row: family, split, path, n, success, ci_low,
ci_high (95% Wilson), causes (failed episodes per exclusive cause, `base.failure_causes`),
and the paper's rate for the seen paths it reports, so the gap reads off the table.

    python bench/path_rates.py                         # C engine, 200 per seen path
    python bench/path_rates.py --engine mjx --per-path 256 --out bench/results/path_rates_mjx.json
    python bench/path_rates.py --quick
"""

from __future__ import annotations

import argparse
import time

import jax
from common import run_info, write_result

from vinejax import runtime
from vinejax.data import ground_truth, report
from vinejax.envs import engine, registry

# The paper's per-path rates from human demonstrations (a range as (lo, hi)); order names
# follow collect.task_paths. "any order with rectangular early" covers every 3-socket
# order that does not seat the rectangular charger last.
PAPER = {
    "plug": {
        "3s/small>round>rectangular": (0.96, 0.96),
        "3s/small>rectangular>round": (0.0, 0.18),
        "3s/round>rectangular>small": (0.0, 0.18),
        "3s/rectangular>small>round": (0.0, 0.18),
        "3s/rectangular>round>small": (0.0, 0.18),
        "2s/small>rectangular": (1.0, 1.0),
        "2s/rectangular>small": (0.09, 0.09),
    },
    "drawer": {
        "box/push": (1.0, 1.0),
        "box/pick": (0.55, 0.55),
        "box/leave": (0.30, 0.35),
        "can/pick": (0.91, 1.0),
        "can/push": (0.45, 0.45),
        "can/leave": (0.0, 0.05),
    },
}


def path_table(task, params, configs, per_path: int, batch: int, key) -> tuple[list, dict]:
    t0 = time.perf_counter()
    rates = ground_truth.path_rates(task, params, configs, per_path, key, batch)
    rows = [r.as_row() for r in rates]
    return rows, {"episodes": sum(r["n"] for r in rows), "wall_s": time.perf_counter() - t0}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--engine", default=None, choices=engine.ENGINES)
    ap.add_argument("--task", default="all", choices=registry.names() + ("all",))
    ap.add_argument("--per-path", type=int, default=200, help="episodes per seen path")
    ap.add_argument("--unseen-per-path", type=int, default=50)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    runtime.configure()
    physics = args.engine or engine.default_engine()
    if args.quick:
        args.per_path, args.unseen_per_path, args.batch = 2, 1, 32
    out = args.out or f"bench/results/path_rates{'_quick' if args.quick else ''}.json"
    result = {
        **run_info("mujoco", "mujoco-mjx", seeds={"seed": args.seed}),
        "engine": physics,
        "per_path": {"seen": args.per_path, "unseen": args.unseen_per_path},
        "interval": "95% Wilson score",
        "causes": "one exclusive cause per failed episode (vinejax.envs.base.first_cause)",
        "rows": [],
        "runs": [],
    }
    tasks = registry.names() if args.task == "all" else (args.task,)
    for t, name in enumerate(tasks):
        task = registry.get(name)
        params = task.make_params(engine=physics)
        for s, (split, configs, per_path) in enumerate(
            (("seen", task.seen, args.per_path), ("unseen", task.unseen, args.unseen_per_path))
        ):
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(args.seed), t), s)
            rows, run = path_table(task, params, configs, per_path, args.batch, key)
            print(report.format_table(rows, f"{name} {split} ({physics})"), flush=True)
            for r in rows:
                paper = PAPER[name].get(r["path"]) if split == "seen" else None
                gap = None
                if paper is not None:
                    lo, hi = paper
                    gap = max(lo - r["success_rate"], r["success_rate"] - hi, 0.0)
                result["rows"].append(
                    {
                        "family": name,
                        "split": split,
                        "path": r["path"],
                        "n": r["n"],
                        "success": r["success_rate"],
                        "ci_low": r["ci_low"],
                        "ci_high": r["ci_high"],
                        "causes": r.get("causes", {}),
                        "paper": paper,
                        "gap_to_paper": gap,
                    }
                )
            result["runs"].append({"family": name, "split": split, **run})
            write_result(out, result)
    write_result(out, result, complete=True)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
