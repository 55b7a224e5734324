"""The `vinejax` command.

vinejax demo                          # a tiny plug-insertion dataset on CPU and its statistics
vinejax collect --task drawer --episodes 240 --out runs/data/drawer --png drawer.png
"""

from __future__ import annotations

import argparse
import sys


def _collect(args) -> int:
    import jax

    from vinejax import io, parallel
    from vinejax.data import collect, datasets, report
    from vinejax.envs import drawer, plug

    task = {"plug": plug, "drawer": drawer}[args.task]
    configs = {"seen": task.SEEN, "unseen": task.UNSEEN, "all": task.CONFIG_NAMES}.get(
        args.configs, tuple(c for c in args.configs.split(",") if c)
    )
    schedule = collect.balanced_schedule(task, args.episodes, configs)
    mesh = parallel.make_mesh() if jax.device_count() > 1 else None
    print(
        f"{args.episodes} {args.task} episodes over {len(schedule.paths)} paths on "
        f"{jax.device_count()} x {jax.devices()[0].device_kind}; the first batch compiles MJX "
        "(minutes on a CPU)",
        flush=True,
    )
    timing = collect.collect_dataset(
        task,
        schedule,
        args.out,
        jax.random.key(args.seed),
        args.batch,
        n_steps=args.steps,
        mesh=mesh,
        info={"seed": args.seed, "configs": list(configs)},
    )
    ds = datasets.load(args.out)
    print(report.summary(ds, timing))
    rows = report.dataset_rows(ds)
    if args.png:
        report.plot_tree(rows, args.png, f"{args.task}: {len(ds)} demonstrations")
        print(f"path tree: {args.png}")
    if args.json:
        io.atomic_write_json(args.json, {"task": args.task, "paths": rows, "timing": timing})
    return 0


def _add_collect_args(p, task="plug", episodes=16, configs="seen", out=None) -> None:
    p.add_argument("--task", choices=("plug", "drawer"), default=task)
    p.add_argument("--episodes", type=int, default=episodes)
    p.add_argument("--batch", type=int, default=256, help="episodes per rollout (all devices)")
    p.add_argument(
        "--configs",
        default=configs,
        help="seen | unseen | all | comma-separated configuration names",
    )
    p.add_argument("--out", default=out, required=out is None, help="dataset directory (replaced)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--steps", type=int, default=None, help="control steps (default: the task limit)"
    )
    p.add_argument("--png", default=None, help="draw the path tree to this PNG")
    p.add_argument("--json", default=None, help="write per-path statistics and timings here")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="vinejax", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = ap.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo", help="collect a tiny plug dataset (seen/A/2s) and print its statistics"
    )
    _add_collect_args(demo, episodes=2, configs="seen/A/2s", out="runs/demo/plug")
    collect = sub.add_parser("collect", help="collect a demonstration dataset balanced over paths")
    _add_collect_args(collect)
    args = ap.parse_args(argv)

    from vinejax import runtime

    runtime.configure()
    return _collect(args)


if __name__ == "__main__":
    sys.exit(main())
