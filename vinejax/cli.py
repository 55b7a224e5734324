"""The `vinejax` command.

vinejax demo                          # both task families, 20 episodes per path, and their statistics
vinejax collect --task drawer --episodes 240 --out runs/data/drawer --png drawer.png
"""

from __future__ import annotations

import argparse
import sys


def _collect(args) -> int:
    import jax

    from vinejax import io, parallel
    from vinejax.data import collect, datasets, pipeline, report
    from vinejax.envs import drawer, engine, plug

    task = {"plug": plug, "drawer": drawer}[args.task]
    physics = args.engine or engine.default_engine()
    params = task.make_params(engine=physics, threads=args.threads)
    configs = {"seen": task.SEEN, "unseen": task.UNSEEN, "all": task.CONFIG_NAMES}.get(
        args.configs, tuple(c for c in args.configs.split(",") if c)
    )
    schedule = collect.balanced_schedule(task, args.episodes, configs)
    mesh = parallel.make_mesh() if jax.device_count() > 1 else None
    where = (
        f"MuJoCo C on {params.c_engine.threads} threads"
        if physics == engine.C
        else f"MJX on {jax.device_count()} x {jax.devices()[0].device_kind}"
    )
    compile_note = (
        "minutes on a CPU"
        if physics == engine.MJX and jax.default_backend() == "cpu"
        else "seconds"
    )
    print(
        f"{args.episodes} {args.task} episodes over {len(schedule.paths)} paths, engine "
        f"{physics} ({where}); the first batch compiles ({compile_note})",
        flush=True,
    )
    timing = pipeline.collect_dataset(
        task,
        schedule,
        args.out,
        jax.random.key(args.seed),
        args.batch,
        params=params,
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


def _add_collect_args(p, demo: bool = False) -> None:
    if demo:
        p.add_argument("--task", choices=("plug", "drawer", "all"), default="all")
        p.add_argument("--per-path", type=int, default=20, help="episodes per path")
        p.add_argument("--out", default="runs/demo", help="datasets go to OUT/TASK (replaced)")
    else:
        p.add_argument("--task", choices=("plug", "drawer"), default="plug")
        p.add_argument("--episodes", type=int, default=16)
        p.add_argument(
            "--configs", default="seen", help="seen | unseen | all | comma-separated names"
        )
        p.add_argument("--out", required=True, help="dataset directory (replaced)")
    p.add_argument("--batch", type=int, default=256, help="episodes per rollout (all devices)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--steps", type=int, default=None, help="control steps (default: the task limit)"
    )
    p.add_argument(
        "--engine",
        choices=("mjx", "c"),
        default=None,
        help="physics: mjx (one XLA program; default with an accelerator) or c (MuJoCo C on "
        "host threads; default on a CPU)",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="C engine threads (default: all cores)"
    )
    p.add_argument("--png", default=None, help="draw the path tree to this PNG")
    p.add_argument("--json", default=None, help="write per-path statistics and timings here")


def _demo(args) -> int:
    """Every path of each family with `--per-path` episodes, each family its own dataset."""
    import argparse as _argparse

    from vinejax.data import collect
    from vinejax.envs import drawer, plug

    tasks = {"plug": plug, "drawer": drawer}
    for name in ("plug", "drawer") if args.task == "all" else (args.task,):
        n_paths = len(collect.task_paths(tasks[name]))
        one = _argparse.Namespace(
            **{
                **vars(args),
                "task": name,
                "episodes": args.per_path * n_paths,
                "configs": "seen",
                "out": f"{args.out}/{name}",
            }
        )
        if _collect(one):
            return 1
        print()
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="vinejax", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = ap.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo", help="collect every path of both task families (seen) and print their statistics"
    )
    _add_collect_args(demo, demo=True)
    collect = sub.add_parser("collect", help="collect a demonstration dataset balanced over paths")
    _add_collect_args(collect)
    args = ap.parse_args(argv)

    from vinejax import runtime

    runtime.configure()
    return _demo(args) if args.command == "demo" else _collect(args)


if __name__ == "__main__":
    sys.exit(main())
