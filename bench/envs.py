"""Environment throughput with the scripted operator in the loop, per engine.

What is timed is the real collection path: `collect.simulate` (operator act -> env step,
vmapped, one while loop) continued from mid-episode states. A batch is a balanced
schedule over every path and configuration of the task; it is first advanced
`--warmup-steps` control steps (reach, grasp, carry: contacts on), then the same
`--steps`-step continuation from those states is timed `--repeats` times (every sample
kept). Params are arguments of the jitted program, as in collection, not constants.

Rates count live control steps only: an episode that finishes inside the window stops
counting (finished episodes are frozen), and the fractions of episodes done, failed and
diverged by the end of the window are reported. Memory is the compiled program's own
(`memory_analysis`: arguments + outputs + temporaries), not a process high-water mark.

Side by side in one run:
- `--engine c` (CPUs): the C engine at 1 thread and at every core (`--threads`), raw
  MuJoCo C physics on the same states (`mujoco.rollout`, the same substeps with the
  control held: what the C engine could at best reach; timed in alternation with the C
  engine, one run of each per repeat, and `fraction_of_raw` is the median of the
  per-repeat ratios), and MJX on the same CPU at `--mjx-batches` with the same protocol,
  compiled with XLA's defaults and without XLA:CPU's fusion emitters (`--mjx-xla`).
  Writes bench/results/env_c.json.
- `--engine mjx` (accelerators): MJX at `--batches`, and a C-engine reference row on the
  host's cores in the same run. With `--physics`, each row also times MJX's physics alone
  on the same states (the control held, no operator or task code), in alternation with
  the whole loop: `physics_share` is physics' part of a control step. Writes
  bench/results/env_{task}.json.

    python bench/envs.py --engine c --task all        # CPU: C vs raw C vs MJX-on-CPU
    python bench/envs.py --engine mjx --task plug     # GPU: batches 1024 ... 16384
    python bench/envs.py --engine c --quick           # a smoke test
"""

from __future__ import annotations

import argparse
import copy
import functools
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np
from common import measure, run_info, write_result

from vinejax import runtime
from vinejax.data import collect
from vinejax.envs import base, drawer, engine, plug, robot

TASKS = {"plug": plug, "drawer": drawer}
# MJX-on-CPU compiler options: XLA's defaults, and XLA:CPU's MLIR fusion emitters off at
# LLVM O1, which runs MJX's physics about 12x faster on these CPUs (a 3-episode drawer
# rollout: 1.0 s against 12.5 s for 60 control steps) but not alike: that rollout's Leave
# episode, stalled against the box at the close, diverges there and not at the defaults.
MJX_XLA = {
    "default": None,
    "no-fusion-emitters": {
        "xla_cpu_use_fusion_emitters": False,
        "xla_backend_optimization_level": 1,
    },
}


# collect.simulate's loop returning the states (its outcome alone drops them); n_steps is
# traced, so warm-up and timed calls share one program
simulate = jax.jit(collect.run_episodes, static_argnums=0)


def start_batch(task, params, batch: int, seed: int = 0, compiler_options=None):
    """(state [B], operator [B]) of a balanced batch at its episodes' start."""
    sched = collect.balanced_schedule(task, batch)
    idx = np.arange(batch) % len(sched)
    start = jax.jit(
        jax.vmap(lambda *a: collect._start(task, params, *a)), compiler_options=compiler_options
    )
    return start(
        jax.random.split(jax.random.key(seed), batch),
        jnp.asarray(sched.config_ids[idx]),
        collect.ops.profile_batch(jnp.asarray(sched.profile_ids[idx])),
        jnp.asarray(sched.plans[idx]),
        jnp.asarray(sched.plan_lens[idx]),
    )


def time_engine(
    task,
    params,
    batch: int,
    steps: int,
    warmup_steps: int,
    repeats: int,
    partner=None,
    compiler_options=None,
) -> tuple[dict, tuple, tuple | None]:
    """One row: the operator-in-the-loop continuation of a mid-episode batch.

    partner(state, op) -> a zero-argument callable: another workload on the same episodes,
    timed in alternation with this one (`measure`'s between). compiler_options: XLA's, for
    the batch's programs. Returns (row, (state, op), (the partner's callable, its timed
    runs) or None)."""
    state, op = start_batch(task, params, batch, compiler_options=compiler_options)
    t = time.perf_counter()
    compiled = simulate.lower(task, params, state, op, jnp.int32(steps)).compile(compiler_options)
    compile_s = time.perf_counter() - t
    state, op = compiled(params, state, op, jnp.int32(warmup_steps))  # n_steps is traced
    fn = lambda s, o: compiled(params, s, o, jnp.int32(steps))
    other = None if partner is None else partner(state, op)
    timing = measure(fn, state, op, repeats=repeats, budget_s=120.0, between=other)
    final, _ = fn(state, op)
    live = int(np.sum(np.asarray(final.step) - np.asarray(state.step)))
    mem = compiled.memory_analysis()
    done = np.asarray(final.done)
    return (
        {
            "batch": batch,
            "steps": steps,
            "warmup_steps": warmup_steps,
            "live_ctrl_steps": live,
            "ctrl_steps_per_s": live / timing.median_s,
            "physics_steps_per_s": live * params.sim.substeps / timing.median_s,
            "done_at_start": float(np.mean(np.asarray(state.done))),
            "done": float(np.mean(done)),
            "failed": float(np.mean(np.asarray(final.failure))),
            "diverged": float(np.mean(np.asarray(final.info["diverged"]))),
            "program_bytes": None
            if mem is None
            else int(
                mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
            ),
            **timing.to_json(),
            "compile_s": compile_s,  # lower + compile of the timed program (warm-up reused it)
            "compiler_options": compiler_options,
        },
        (state, op),
        None if other is None else (other, list(timing.between_s)),
    )


@jax.jit
def _mjx_physics_loop(params, data, info, n_steps):
    """n_steps control periods of MJX physics alone, each environment's control held."""
    period = jax.vmap(lambda d, i: base.physics(params, d, i, d.ctrl)[0])
    return jax.lax.fori_loop(0, n_steps, lambda _, d: period(d, info), data)


def mjx_physics(params, steps: int):
    """A `time_engine` partner: MJX's physics alone on the same episodes (no operator, no
    task code), `steps` control periods from the same states with the control held: what
    MJX's share of a control step is. Returns partner(state, op) -> a zero-argument callable."""

    def partner(state, op):
        def go():
            jax.block_until_ready(_mjx_physics_loop(params, state.data, state.info, steps))

        go.envs, go.steps = int(state.done.shape[0]), steps
        return go

    return partner


def recorded_ctrl(task, params, state, op, steps: int) -> np.ndarray:
    """float32[B, steps, nu]: the controls the operator gives these episodes over their
    next `steps` control steps."""
    _, traj = collect.simulate(task, params, state, op, steps, record=True)
    return np.asarray(jax.vmap(jax.vmap(robot.action_to_ctrl))(traj.action))


def raw_c_physics(task, params, state, op, steps: int, threads: int):
    """MuJoCo C alone on the same episodes: `mujoco.rollout` from the same states with the
    controls the operator gave in the timed window (recorded once), one MjModel per
    environment (its geometry), `threads` threads. The ceiling of what the C engine, with
    the operator and task code around it, could reach. Returns a zero-argument callable
    that runs it once (`.envs` environments for `.steps` control steps)."""
    mj = task.make_model(params.sim)[0]
    info = jax.tree.map(np.asarray, state.info)
    data = jax.tree.map(np.asarray, state.data)
    live = np.flatnonzero(~np.asarray(state.done))
    models = []
    for i in live:
        m = copy.deepcopy(mj)
        for name, value in base.model_fields(info).items():
            getattr(m, name)[:] = value[i]
        models.append(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    d = mujoco.MjData(mj)
    x0 = np.zeros((len(live), mujoco.mj_stateSize(mj, spec)))
    for j, i in enumerate(live):
        d.qpos[:], d.qvel[:], d.time = data.qpos[i], data.qvel[i], float(data.time[i])
        mujoco.mj_getState(mj, d, x0[j], spec)
    ctrl = recorded_ctrl(task, params, state, op, steps)[live]
    ctrl = np.repeat(ctrl, params.sim.substeps, axis=1).astype(np.float64)
    datas = [mujoco.MjData(mj) for _ in range(threads)]
    warm = data.qacc_warmstart[live].astype(np.float64)

    def go():
        # rollout's threads inherit this thread's affinity, which vinejax.runtime pinned
        # to one core for XLA: let them use every core the C engine's threads may use
        pinned = os.sched_getaffinity(0)
        os.sched_setaffinity(0, set(engine._cores()))
        try:
            mujoco.rollout.rollout(models, datas, x0, ctrl, initial_warmstart=warm)
        finally:
            os.sched_setaffinity(0, pinned)

    go.envs, go.steps = len(live), steps
    return go


def raw_c_row(go, threads: int, substeps: int, samples: list[float]) -> dict:
    """The row of `raw_c_physics`'s callable `go` from its timed runs."""
    median = float(np.median(samples))
    ctrl_steps = go.envs * go.steps
    return {
        "batch": go.envs,
        "threads": threads,
        "physics_steps_per_s": ctrl_steps * substeps / median,
        "ctrl_steps_per_s": ctrl_steps / median,
        "median_s": median,
        "samples_s": samples,
    }


def physics_row(row: dict, go, samples: list[float]) -> dict:
    """physics_only (the `mjx_physics` partner's rate) and physics_share: per repeat, the
    time of an environment's control period of physics alone over that of a live control
    step of the whole loop (run back to back), median over repeats."""
    steps = go.envs * go.steps
    shares = [(p / steps) / (e / row["live_ctrl_steps"]) for e, p in zip(row["samples_s"], samples)]
    median = float(np.median(samples))
    return {
        "physics_only": {
            "ctrl_steps_per_s": steps / median,
            "median_s": median,
            "samples_s": samples,
        },
        "physics_share": float(np.median(shares)),
    }


def print_row(label: str, row: dict) -> None:
    mem = row.get("program_bytes")
    print(
        f"{label:34} {row['batch']:6d} {row['ctrl_steps_per_s']:12.0f} "
        f"{row.get('physics_steps_per_s', 0):12.0f} {row.get('compile_s', 0):8.1f} "
        f"{(mem or 0) / 2**20:9.1f}  done {row.get('done', 0):.2f} "
        f"failed {row.get('failed', 0):.2f} diverged {row.get('diverged', 0):.2f}",
        flush=True,
    )


def bench_c(args, tasks) -> None:
    out = args.out or f"bench/results/env_c{'_quick' if args.quick else ''}.json"
    cores = engine._cores()
    threads_list = sorted({len(cores) if t == "all" else int(t) for t in args.threads})
    result = {
        **run_info("mujoco", "mujoco-mjx", seeds={"schedule": 0}),
        "engine": "c",
        "cores": len(cores),
        # cores XLA's threads may use (vinejax.runtime pins them to one on CPU-only machines)
        "xla_cores": len(os.sched_getaffinity(0)),
        "protocol": __doc__.split("\n\n")[1].replace("\n", " "),
        "goal": {"per_core_ctrl_steps_per_s": 1500, "fraction_of_raw": 0.75, "vs_mjx_cpu": 75},
        "rows": [],
    }
    print(
        f"{'row':34} {'batch':>6} {'ctrl/s':>12} {'physics/s':>12} {'compile':>8} {'prog MiB':>9}"
    )
    for name in tasks:
        task = TASKS[name]
        mjx_rows = []
        for b, xla in [(b, x) for b in args.mjx_batches for x in args.mjx_xla]:
            params = task.make_params(engine="mjx")
            options = MJX_XLA[xla]
            row, _, _ = time_engine(
                task, params, b, args.mjx_steps, args.warmup_steps, 3, compiler_options=options
            )
            mjx_rows.append({"task": name, "engine": "mjx", "threads": 1, "xla": xla, **row})
            print_row(f"{name} mjx-on-cpu ({xla})", mjx_rows[-1])
            result["rows"].append(mjx_rows[-1])
            write_result(out, result)
        best_mjx = max(mjx_rows, key=lambda r: r["ctrl_steps_per_s"]) if mjx_rows else None
        for batch, threads in [(b, t) for b in args.c_batches for t in threads_list]:
            params = task.make_params(engine="c", threads=threads)
            raw_c = functools.partial(
                raw_c_physics, task, params, steps=args.steps, threads=threads
            )
            row, (state, op), (go, raw_s) = time_engine(
                task, params, batch, args.steps, args.warmup_steps, args.repeats, partner=raw_c
            )
            raw = raw_c_row(go, threads, params.sim.substeps, raw_s)
            # per repeat, the ratio of two runs back to back: the machine's drift cancels
            fractions = [
                row["live_ctrl_steps"] * r / (e * go.envs * go.steps)
                for e, r in zip(row["samples_s"], raw_s)
            ]
            row = {
                "task": name,
                "engine": "c",
                "threads": threads,
                **row,
                "per_core_ctrl_steps_per_s": row["ctrl_steps_per_s"] / threads,
                "raw_c": raw,
                "fraction_of_raw": float(np.median(fractions)),
                "fraction_of_raw_per_repeat": fractions,
            }
            same = [r for r in mjx_rows if r["batch"] == batch]
            if same:  # MJX on this CPU at the same batch, same protocol, its best XLA options
                best_same = max(r["ctrl_steps_per_s"] for r in same)
                row["vs_mjx_cpu_same_batch"] = row["ctrl_steps_per_s"] / best_same
            if best_mjx:
                row["mjx_cpu_best"] = {
                    k: best_mjx[k] for k in ("batch", "xla", "ctrl_steps_per_s", "compile_s")
                }
                row["vs_mjx_cpu_best"] = row["ctrl_steps_per_s"] / best_mjx["ctrl_steps_per_s"]
            print_row(f"{name} c x{threads}", row)
            print_row(f"{name} raw C x{threads}", raw)
            extra = f"  vs MJX-on-CPU best {row['vs_mjx_cpu_best']:.0f}x" if best_mjx else ""
            print(f"   fraction of raw C {row['fraction_of_raw']:.2f}{extra}", flush=True)
            result["rows"].append(row)
            write_result(out, result)
    write_result(out, result, complete=True)
    print(f"wrote {out}")


def bench_mjx(args, tasks) -> None:
    for name in tasks:
        task = TASKS[name]
        out = args.out or f"bench/results/env_{name}{'_quick' if args.quick else ''}.json"
        result = {
            **run_info("mujoco", "mujoco-mjx", seeds={"schedule": 0}),
            "engine": "mjx",
            "task": name,
            "protocol": __doc__.split("\n\n")[1].replace("\n", " "),
            "goal": {"ctrl_steps_per_s": 150_000},
            "rows": [],
        }
        print(
            f"{'row':34} {'batch':>6} {'ctrl/s':>12} {'physics/s':>12} {'compile':>8} {'prog MiB':>9}"
        )
        params = task.make_params(engine="mjx")
        partner = mjx_physics(params, args.steps) if args.physics else None
        for b in args.batches:
            t = time.perf_counter()
            row, _, physics = time_engine(
                task, params, b, args.steps, args.warmup_steps, args.repeats, partner=partner
            )
            row = {"task": name, "engine": "mjx", **row, "wall_s": time.perf_counter() - t}
            if physics is not None:
                row |= physics_row(row, *physics)
            print_row(f"{name} mjx", row)
            if physics is not None:
                print(
                    f"   physics alone {row['physics_only']['ctrl_steps_per_s']:.0f} ctrl/s: "
                    f"{row['physics_share']:.2f} of a control step",
                    flush=True,
                )
            result["rows"].append(row)
            write_result(out, result)
        if args.c_batch:
            # the C engine's JAX side belongs on the host CPU, next to its physics threads
            threads = len(engine._cores())
            with jax.default_device(jax.devices("cpu")[0]):
                cparams = task.make_params(engine="c", threads=threads)
                row, _, _ = time_engine(
                    task, cparams, args.c_batch, args.steps, args.warmup_steps, min(args.repeats, 3)
                )
            result["c_reference"] = {"task": name, "engine": "c", "threads": threads, **row}
            print_row(f"{name} c x{threads} (reference)", row)
        write_result(out, result, complete=True)
        print(f"wrote {out}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--engine", default="c", choices=engine.ENGINES)
    ap.add_argument("--task", default="all", choices=("plug", "drawer", "all"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--batches", default="1024,4096,16384", help="MJX batches (--engine mjx)")
    ap.add_argument(
        "--c-batches", default="16,64", help="C engine batches (--engine c; include MJX's)"
    )
    ap.add_argument(
        "--c-batch", type=int, default=256, help="C reference batch (--engine mjx; 0: none)"
    )
    ap.add_argument(
        "--physics",
        action="store_true",
        help="--engine mjx: also time MJX's physics alone on the same episodes",
    )
    ap.add_argument(
        "--threads", default="1,all", help="C engine thread counts (--engine c; all: every core)"
    )
    ap.add_argument("--mjx-batches", default="16,64", help="MJX-on-CPU batches (--engine c)")
    ap.add_argument(
        "--mjx-xla",
        default="default,no-fusion-emitters",
        help="MJX-on-CPU compiler options (--engine c): MJX_XLA's names",
    )
    ap.add_argument("--steps", type=int, default=40, help="timed control steps per call")
    ap.add_argument("--mjx-steps", type=int, default=5, help="timed steps of MJX on a CPU")
    ap.add_argument("--warmup-steps", type=int, default=100, help="steps into the episodes")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    runtime.configure()
    tasks = ("plug", "drawer") if args.task == "all" else (args.task,)
    parse = lambda s: [int(b) for b in s.split(",") if b]
    args.batches, args.mjx_batches = parse(args.batches), parse(args.mjx_batches)
    args.c_batches = parse(args.c_batches)
    args.threads = [t for t in args.threads.split(",") if t]
    if bad := [t for t in args.threads if t != "all" and not (t.isdigit() and int(t) > 0)]:
        ap.error(f"bad --threads {bad}: positive integers or 'all'")
    args.mjx_xla = [x for x in args.mjx_xla.split(",") if x]
    if unknown := set(args.mjx_xla) - set(MJX_XLA):
        ap.error(f"unknown --mjx-xla {sorted(unknown)}; valid: {', '.join(MJX_XLA)}")
    if args.quick:
        args.batches, args.c_batches, args.c_batch = [4], [8], 8
        args.mjx_batches, args.steps, args.warmup_steps, args.repeats = [], 5, 5, 3
    (bench_c if args.engine == "c" else bench_mjx)(args, tasks)


if __name__ == "__main__":
    os.environ.setdefault("VINEJAX_PIN", "1")
    main()
