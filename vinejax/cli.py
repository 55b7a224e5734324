"""The `vinejax` command.

vinejax demo                          # every path of both task families, 20 episodes each
vinejax collect --task drawer --episodes 240 --out runs/data/drawer --png drawer.png
vinejax inspect runs/data/drawer      # verify a dataset and print its statistics
vinejax train-system2 --data runs/data/drawer --out runs/sys2/drawer --steps 2000

Every argument is checked before any work starts or any file is touched; a bad one is
reported on one line (exit code 2, `--debug` shows the traceback of any failure). A
directory that holds a dataset is replaced only with --overwrite (once the new one is
complete) or added to with --append. Ctrl-C stops a collection within seconds and keeps
its whole shards (exit code 130).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import signal
import sys
import threading
from pathlib import Path

EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130
CONFIG_GROUPS = ("seen", "unseen", "all")


class UsageError(Exception):
    """A bad argument: one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message}")


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an integer; expected a positive integer"
        ) from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not positive; expected 1 or more")
    return value


def _tasks():
    from vinejax.envs import registry

    return {name: registry.get(name) for name in registry.names()}


def _config_help() -> str:
    lines = ["configurations (--configs: seen, unseen, all or a comma-separated list of names):"]
    for name, task in _tasks().items():
        lines.append(f"  {name}: {', '.join(task.config_names)}")
    return "\n".join(lines)


def _configs(task, spec: str) -> tuple[str, ...]:
    """--configs as configuration names of `task`."""
    names = task.config_names
    valid = f"valid: {', '.join(CONFIG_GROUPS)} or a comma-separated list of {', '.join(names)}"
    groups = {"seen": task.seen, "unseen": task.unseen, "all": names}
    if spec in groups:
        return tuple(groups[spec])
    chosen = tuple(c.strip() for c in spec.split(",") if c.strip())
    if not chosen:
        raise UsageError(f"--configs {spec!r} names no configuration; {valid}")
    for c in chosen:
        if c not in names:
            raise UsageError(f"--configs: unknown {task.name} configuration {c!r}; {valid}")
    return chosen


def _seeds(manifest: dict) -> list[int]:
    """The --seed of a dataset's collection and of each append to it (those recorded)."""
    infos = [manifest["info"], *(a.get("info", {}) for a in manifest.get("appended", []))]
    return sorted({i["seed"] for i in infos if isinstance(i.get("seed"), int)})


def _output_file(path: str | None, flag: str, suffix: str, out: str | None = None) -> None:
    if path is None:
        return
    p = Path(path)
    if p.suffix.lower() != suffix:
        raise UsageError(f"{flag} {path!r}: expected a file name ending in {suffix}")
    if out is not None and Path(out).resolve() in p.resolve().parents:
        raise UsageError(
            f"{flag} {path!r}: inside the dataset directory {out}, which holds only the "
            "dataset; write it elsewhere"
        )
    if p.is_dir():
        raise UsageError(f"{flag} {path!r} is a directory; expected a {suffix} file")
    above = next(q for q in (p.parent, *p.parent.parents) if q.exists())
    if not above.is_dir() or not os.access(above, os.W_OK | os.X_OK):
        raise UsageError(
            f"{flag} {path!r}: cannot be written ({above} is not a writable directory)"
        )


def _per_task(path: str | None, name: str, several: bool) -> str | None:
    """demo: one output file per task where the demo runs several."""
    if path is None or not several:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}_{name}{p.suffix}"))


def _jobs(args) -> list[dict]:
    """The collections a demo/collect command will run, every argument checked."""
    import jax

    from vinejax.data import collect, datasets
    from vinejax.envs import engine

    tasks = _tasks()
    physics = args.engine or engine.default_engine()
    if args.command == "demo":
        names = tuple(tasks) if args.task == "all" else (args.task,)
        specs = [(n, "seen", None, f"{args.out}/{n}") for n in names]
    else:
        names = (args.task,)
        specs = [(args.task, args.configs, args.episodes, args.out)]
    if args.png and importlib.util.find_spec("matplotlib") is None:
        raise UsageError("--png needs matplotlib: pip install 'vinejax[notebooks]'")
    jobs = []
    for name, spec, episodes, out in specs:
        task = tasks[name]
        configs = _configs(task, spec)
        if episodes is None:  # demo: --per-path episodes of every path
            episodes = args.per_path * len(collect.task_paths(task, configs))
        try:
            schedule = collect.balanced_schedule(task, episodes, configs)
        except ValueError as e:
            raise UsageError(str(e)) from None
        try:
            old = datasets.check_target(
                out,
                task.name,
                overwrite=args.overwrite,
                append=args.append,
                paths=schedule.paths,
                flags=("--overwrite", "--append"),
            )
        except datasets.DatasetError as e:
            raise UsageError(f"--out {e}") from None
        if old is not None and args.seed in (used := _seeds(old)):
            raise UsageError(
                f"--seed {args.seed}: {out} was collected with seeds "
                f"{', '.join(map(str, used))}; appending with one of them repeats its episodes "
                "(its batches' keys come from the seed): pass another --seed"
            )
        params = task.make_params(engine=physics, threads=args.threads)
        if args.lanes is not None and args.lanes > 1 and physics != engine.C:
            raise UsageError(f"--lanes {args.lanes}: lanes are for --engine c, not {physics}")
        if args.lanes is not None and args.lanes > 1 and jax.device_count() > 1:
            raise UsageError(
                f"--lanes {args.lanes}: lanes are for one device; this host has "
                f"{jax.device_count()}, over which each batch is split"
            )
        if args.steps is not None and args.steps > params.max_steps:
            raise UsageError(
                f"--steps {args.steps}: more than the {name} episode limit {params.max_steps} "
                f"(episodes fail there); expected 1 to {params.max_steps}"
            )
        png = _per_task(args.png, name, len(names) > 1)
        js = _per_task(args.json, name, len(names) > 1)
        _output_file(png, "--png", ".png", out)
        _output_file(js, "--json", ".json", out)
        jobs.append(dict(task=task, params=params, schedule=schedule, out=out, png=png, json=js))
    return jobs


def _timing_line(t: dict) -> str:
    from vinejax.data import pipeline

    if t["rate_basis"] == "steady":
        first = "the first batch" if t["lanes"] == 1 else f"the first {t['lanes']} batches"
        basis = f"after {first} ({t['batches']} batches)"
    else:
        basis = "in its only batch" if t["batches"] == 1 else f"in its {t['batches']} batches"
        basis += ", compile excluded" if t["compile_s"] is not None else ""
    compiled = f"rollout compile {t['compile_s']:.1f} s, " if t["compile_s"] is not None else ""
    return (
        f"{pipeline.significant(t['episodes_per_s'])} episodes/s {basis}; {compiled}first batch "
        f"{t['first_batch_s']:.1f} s, all {t['wall_s']:.1f} s; batch {t['batch_size']} = "
        f"{t['devices']} device(s) x {t['per_device']}"
    )


def _collect(args, job: dict) -> int:
    import jax

    from vinejax import io, parallel
    from vinejax.data import datasets, pipeline, report
    from vinejax.envs import engine

    task, schedule, params = job["task"], job["schedule"], job["params"]
    physics = params.engine
    mesh = parallel.make_mesh() if jax.device_count() > 1 else None
    lanes = pipeline.lanes_for(params, len(schedule), args.batch, mesh, args.lanes)
    where = (
        f"MuJoCo C on {params.c_engine.threads} threads"
        + (f", {lanes} batches at once" if lanes > 1 else "")
        if physics == engine.C
        else f"MJX on {jax.device_count()} x {jax.devices()[0].device_kind}"
    )
    compile_note = (
        "minutes on a CPU"
        if physics == engine.MJX and jax.default_backend() == "cpu"
        else "seconds"
    )
    print(
        f"{len(schedule)} {task.name} episodes over {len(schedule.paths)} paths into "
        f"{job['out']}, engine {physics} ({where}); compiling first ({compile_note})",
        flush=True,
    )
    timing = pipeline.collect_dataset(
        task,
        schedule,
        job["out"],
        jax.random.key(args.seed),
        args.batch,
        params=params,
        n_steps=args.steps,
        mesh=mesh,
        info={"seed": args.seed, "argv": args.argv},
        progress=sys.stderr,
        overwrite=args.overwrite,
        append=args.append,
        lanes=lanes,
    )
    ds = datasets.load(job["out"])
    print(report.summary(ds))
    print(_timing_line(timing))
    rows = report.dataset_rows(ds)
    if job["png"]:
        report.plot_tree(rows, job["png"], f"{task.name}: {len(ds)} demonstrations")
        print(f"path tree: {job['png']}")
    if job["json"]:
        io.atomic_write_json(job["json"], {"task": task.name, "paths": rows, "timing": timing})
    return 0


def _inspect(args) -> int:
    from vinejax.data import datasets, report

    ds = datasets.load(args.dir, allow_incomplete=True)  # verifies every shard
    m = ds.manifest
    info = m["info"]
    size = sum(s["bytes"] for s in m["shards"])
    print(report.summary(ds))
    print(
        f"schema {m['schema_version']}, task {m['task']}, vocabulary {m['vocabulary']}, "
        f"created {m.get('created', '?')}"
    )
    print(
        f"{'complete' if m['complete'] else 'INCOMPLETE (collection did not finish)'}: "
        f"{len(m['shards'])} shards, {size / 1e6:.1f} MB, every sha256 verified"
    )
    for key in ("engine", "n_steps", "batch_size", "seed", "configs", "argv"):
        if key in info:
            value = ", ".join(map(str, info[key])) if isinstance(info[key], list) else info[key]
            print(f"  {key}: {value}")
    for run in m.get("appended", []):
        print(f"  appended {run.get('created', '?')}: {run.get('info', {}).get('argv', '')}")
    return 0 if m["complete"] else EXIT_FAILED


def _add_collect_args(p, demo: bool = False) -> None:
    if demo:
        p.add_argument("--task", choices=tuple(_tasks()) + ("all",), default="all")
        p.add_argument("--per-path", type=_positive, default=20, help="episodes per path")
        p.add_argument("--out", default="runs/demo", help="datasets go to OUT/TASK")
    else:
        p.add_argument("--task", choices=tuple(_tasks()), default="plug")
        p.add_argument("--episodes", type=_positive, default=16)
        p.add_argument(
            "--configs",
            default="seen",
            help="seen | unseen | all | comma-separated names (listed below)",
        )
        p.add_argument("--out", required=True, help="dataset directory")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a dataset already there (once the new one is complete)",
    )
    where.add_argument(
        "--append",
        action="store_true",
        help="add shards to a dataset already there (same task, paths and vocabulary)",
    )
    p.add_argument(
        "--batch", type=_positive, default=256, help="episodes per rollout (all devices)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--steps", type=_positive, default=None, help="control steps (default: the task limit)"
    )
    p.add_argument(
        "--engine",
        choices=("mjx", "c"),
        default=None,
        help="physics: mjx (one XLA program; default with an accelerator) or c (MuJoCo C on "
        "host threads; default on a CPU)",
    )
    p.add_argument(
        "--threads", type=_positive, default=None, help="C engine threads (default: all cores)"
    )
    p.add_argument(
        "--lanes",
        type=_positive,
        default=None,
        help="C engine: simulate this many batches at once, one's task code beside another's "
        "physics (the same dataset either way; default: 2 with 16 or more C threads and 2 "
        "or more batches, else 1)",
    )
    p.add_argument(
        "--png",
        default=None,
        help="draw the path tree to this PNG"
        + (" (demo: one per task, _TASK added)" if demo else ""),
    )
    p.add_argument("--json", default=None, help="write per-path statistics and timings here")


def _unit(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"{value} is not in (0, 1)")
    return value


def _add_train_system2_args(p) -> None:
    p.add_argument("--data", required=True, help="dataset directory (vinejax collect)")
    p.add_argument("--out", required=True, help="run directory: checkpoint and metrics")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--variant", choices=("full", "tree", "chain"), default="full")
    p.add_argument("--model", choices=("tiny", "small", "large"), default="tiny")
    p.add_argument("--max-len", type=_positive, default=None, help="history tokens per row")
    p.add_argument("--steps", type=_positive, default=1000)
    p.add_argument("--batch", type=_positive, default=8, help="rows per step")
    p.add_argument(
        "--rows",
        choices=("episode", "tuple"),
        default="episode",
        help="a row is a whole episode (all its tuples in one pass) or one D_sys2 tuple",
    )
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--tau", type=_unit, default=0.5, help="expectile tau_e of the value")
    p.add_argument("--gamma", type=float, default=1.0, help="discount, in (0, 1]")
    p.add_argument(
        "--td-lambda", type=float, default=0.0, help="TD(lambda) of the value targets, in [0, 1]"
    )
    p.add_argument("--ema", type=_unit, default=0.995, help="target-parameter EMA decay")
    p.add_argument("--val-fraction", type=_unit, default=0.1)
    p.add_argument("--log-every", type=_positive, default=10)
    p.add_argument("--eval-every", type=_positive, default=100)
    p.add_argument("--save-every", type=_positive, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--length-buckets",
        default="",
        help="comma-separated history lengths (tokens): each step draws from every bucket "
        "in proportion to its size and runs each bucket's rows at its length (cheaper on a "
        "CPU); default one length, --max-len",
    )


def _buckets(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",")) if text else ()
    except ValueError:
        raise UsageError(
            f"--length-buckets {text!r}: expected comma-separated token counts"
        ) from None


def _train_system2_config(args):
    """The TrainConfig of a train-system2 command, every argument checked."""
    import dataclasses

    from vinejax.data import datasets
    from vinejax.system2 import losses, training, variants
    from vinejax.system2 import model as M

    ck = Path(args.out) / training.CHECKPOINT
    if args.resume and not ck.exists():
        raise UsageError(f"--resume: {ck} does not exist; nothing to resume")
    if not args.resume and ck.exists():
        raise UsageError(f"--out {args.out!r} holds a run ({ck}); pass --resume or another --out")
    _output_file(str(Path(args.out) / training.METRICS), "--out", ".json")
    model = M.SIZES[args.model]
    try:
        if args.max_len is not None:
            model = dataclasses.replace(model, max_len=args.max_len)
        loss = losses.LossConfig(
            tau=args.tau, gamma=args.gamma, ema=args.ema, td_lambda=args.td_lambda
        )
        cfg = training.TrainConfig(
            model=model,
            loss=variants.loss_config(args.variant, loss),
            variant=args.variant,
            steps=args.steps,
            batch_size=args.batch,
            whole_episodes=args.rows == "episode",
            lr=args.lr,
            val_fraction=args.val_fraction,
            log_every=args.log_every,
            eval_every=args.eval_every,
            save_every=args.save_every,
            seed=args.seed,
            length_buckets=_buckets(args.length_buckets),
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        manifest = datasets.read_manifest(args.data)
    except datasets.DatasetError as e:
        raise UsageError(f"--data {e}") from None
    if not manifest["complete"]:
        raise UsageError(
            f"--data {args.data}: its collection did not finish (manifest complete: false, "
            f"{manifest['episodes']} episodes in whole shards); collect it again with "
            "--overwrite"
        )
    return cfg


def _train_system2(args, cfg) -> int:
    from vinejax.data import datasets
    from vinejax.system2 import training

    ds = datasets.load(args.data)
    data = training.prepare_data(ds, cfg)
    rows = "episodes" if cfg.whole_episodes else "tuples"
    print(
        f"System 2 ({cfg.variant}) on {data.source}: {int(data.train.episode.shape[0])} "
        f"training tuples, {int(data.val.episode.shape[0])} validation; {cfg.steps} steps "
        f"of {cfg.batch_size} {rows}",
        flush=True,
    )
    m = training.train(cfg, data, args.out, resume=args.resume, progress=sys.stderr)
    last = m["val"][-1] if m["val"] else {}
    print(
        f"done: step {m['train'][-1]['step'] if m['train'] else 0}, validation loss "
        f"{last.get('loss', float('nan')):.4f}; {Path(args.out) / training.CHECKPOINT}, "
        f"{Path(args.out) / training.METRICS}"
    )
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="vinejax", description=__doc__, formatter_class=_Help)
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    epilog = _config_help()
    demo = sub.add_parser(
        "demo",
        help="collect every path of both task families (seen) and print their statistics",
        description="Collects --per-path episodes of every path of each task family (seen "
        "configurations) into OUT/TASK and prints per-path statistics.",
        epilog=epilog,
        formatter_class=_Help,
    )
    _add_collect_args(demo, demo=True)
    coll = sub.add_parser(
        "collect",
        help="collect a demonstration dataset balanced over paths",
        description="Collects a demonstration dataset balanced over the paths of the "
        "selected configurations and prints per-path statistics.",
        epilog=epilog,
        formatter_class=_Help,
    )
    _add_collect_args(coll)
    insp = sub.add_parser(
        "inspect",
        help="verify a dataset and print its statistics, schema and provenance",
        description="Verifies every shard of a dataset (hashes, sizes, counts) and prints "
        "its per-path table, counts, schema and how it was collected; exit code 1 if it is "
        "incomplete or corrupt.",
        formatter_class=_Help,
    )
    insp.add_argument("dir", help="dataset directory")
    sys2 = sub.add_parser(
        "train-system2",
        help="train the System 2 planner model on a dataset (resumable)",
        description="Trains the System 2 model (proposals, world model, value) on the D_sys2 "
        "tuples of a dataset, with periodic validation, atomic checkpoints and a metrics file "
        "in --out; --resume continues an interrupted run exactly.",
        formatter_class=_Help,
    )
    _add_train_system2_args(sys2)
    for p in (demo, coll, insp, sys2):
        p.add_argument("--debug", action="store_true", help="show tracebacks")
    return ap


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _exit(code: int) -> int:
    """code, or the process's exit with it at once where a batch still runs (a rollout
    that cannot be stopped, MJX's, must not hold the interpreter's exit)."""
    sys.stdout.flush()
    sys.stderr.flush()
    if any(t.name == "vinejax-batch" and t.is_alive() for t in threading.enumerate()):
        os._exit(code)
    return code


def main(argv=None) -> int:
    from vinejax import runtime

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        # only MJX needs the one-core pin; training and inspection step no physics and keep
        # every core (two pinned trainings would share the first core, the rest idle)
        runtime.configure(pin_cpu=False if argv[:1] in (["train-system2"], ["inspect"]) else None)
        args = _parser().parse_args(argv)
        args.argv = argv  # provenance, kept in the manifest
        jobs = _jobs(args) if args.command in ("demo", "collect") else []
        sys2 = _train_system2_config(args) if args.command == "train-system2" else None
    except UsageError as e:
        message = str(e)
        if not message.startswith("vinejax"):
            message = f"vinejax {argv[0] if argv else ''}: error: {message}"
        print(message, file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:  # before any batch runs: nothing to stop or report
        print("vinejax: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        # SIGINT may arrive ignored (a background job); SIGTERM should stop as cleanly
        handlers = {s: signal.signal(s, _interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if args.command == "inspect":
            return _inspect(args)
        if args.command == "train-system2":
            return _train_system2(args, sys2)
        for i, job in enumerate(jobs):
            if i:
                print()
            _collect(args, job)
        return 0
    except KeyboardInterrupt:
        print("vinejax: interrupted", file=sys.stderr)
        return _exit(EXIT_INTERRUPTED)
    except Exception as e:
        if args.debug:
            raise
        from vinejax.data import datasets

        kind = "" if isinstance(e, datasets.DatasetError) else f"{type(e).__name__}: "
        print(f"vinejax {args.command}: error: {kind}{e}".splitlines()[0], file=sys.stderr)
        return _exit(EXIT_FAILED)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
