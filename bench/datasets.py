"""Demonstration datasets at the paper's scale and at a large scale, per task family.

For each family (plug, drawer) and scale (paper: 450 / 240 episodes; large: --large
episodes), collects a dataset balanced over paths (`vinejax collect`), reloads it
(verifying every shard) and reports per-path success, segmentation agreement with the
commanded plans, and collection throughput (episodes/s after the first, compiling
batch; collection = rollout + segmentation + scene graphs + tokens + shard writes).
Writes bench/results/datasets.json and a path-tree PNG per family (paper scale).

    python bench/datasets.py                  # on a GPU
    python bench/datasets.py --quick          # CPU smoke test (a few episodes)
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import jax
from common import run_info

from vinejax import io, runtime
from vinejax.data import collect, datasets, pipeline, report
from vinejax.envs import drawer, plug

PAPER = {"plug": 450, "drawer": 240}
TASKS = {"plug": plug, "drawer": drawer}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--large", type=int, default=20480)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--families", default="plug,drawer")
    ap.add_argument("--scales", default="paper,large")
    ap.add_argument("--out", default="bench/results/datasets.json")
    args = ap.parse_args()
    runtime.configure()
    sizes = {"paper": dict(PAPER), "large": {f: args.large for f in PAPER}}
    if args.quick:
        sizes = {"paper": {"plug": 10, "drawer": 6}, "large": {"plug": 20, "drawer": 12}}
        args.batch = 10
    scratch = Path(tempfile.mkdtemp(prefix="vinejax_datasets_"))
    rows = []
    out_path = args.out if not args.quick else args.out.replace(".json", "_quick.json")
    for scale in args.scales.split(","):
        for family in args.families.split(","):
            task = TASKS[family]
            n = sizes[scale][family]
            schedule = collect.balanced_schedule(task, n)
            root = scratch / f"{family}_{scale}"
            timing = pipeline.collect_dataset(
                task, schedule, root, jax.random.key(1), min(args.batch, n)
            )
            ds = datasets.load(root)
            row = report.dataset_row(ds, timing, scale)
            rows.append(row)
            print(report.summary(ds, timing), flush=True)
            if scale == "paper":
                png = Path(args.out).parent / f"datasets_{family}.png"
                report.plot_tree(
                    row["paths"],
                    png,
                    f"{family}: {len(ds)} demonstrations ({jax.devices()[0].device_kind})",
                )
            shutil.rmtree(root)
            # after every row, so a run cut short keeps what it measured
            io.atomic_write_json(out_path, {**run_info("mujoco", "mujoco-mjx"), "families": rows})
    print(f"\n{'family':7} {'scale':6} {'episodes':>8} {'success':>7} {'seg ok':>6} {'eps/s':>8}")
    for r in rows:
        seg = r["segmentation_recovered"]
        print(
            f"{r['family']:7} {r['scale']:6} {r['episodes']:8d} {r['success_rate']:7.2f} "
            f"{seg if seg is not None else float('nan'):6.3f} {r['episodes_per_s']:8.1f}"
        )


if __name__ == "__main__":
    main()
