"""Where the C engine's control step goes, against raw MuJoCo C, on one thread.

For a mid-episode batch (built as `bench/envs.py` builds it), each repeat times five
workloads back to back on the same live environments and the same controls (the ones
the operator gives in the timed window, recorded once):

- loop: `collect.run_episodes` on the C engine (operator -> env step, as in collection).
  `CEngine.run` and its environment blocks are wrapped with timers, so the loop splits
  into the jitted task program plus the host call's glue (what is outside `CEngine.run`),
  the engine's batch bookkeeping (inside it, outside the blocks) and the blocks;
- engine_f32: `CEngine.run` alone, one call per control period, the state going through
  float32 between periods as it does in the loop (no XLA, no operator);
- engine_f64: the same per-environment calls with the state kept in float64;
- per_env_f64: as engine_f64, but each environment's periods one after another (the
  model fields written once), which is the order `mujoco.rollout` steps in;
- raw_c: `mujoco.rollout` of the same controls (`bench/envs.py`'s raw C: one MjModel per
  environment, substeps with the control held).

Each row gives the median time per live environment-step (us) of each workload, the
median over repeats of each one's ratio to raw_c, and MuJoCo's mean solver iterations per
substep over the window with the state kept in float64 or rounded to float32 between
periods (all of it, positions and velocities, or the warm start). Writes
bench/results/engine_parts.json.

    python bench/engine_parts.py --task all --batches 16,64,256
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from common import run_info, write_result
from envs import TASKS, raw_c_physics, recorded_ctrl, simulate, start_batch

from vinejax import runtime
from vinejax.envs import base, engine

WORKLOADS = ("loop", "engine_f32", "engine_f64", "per_env_f64", "raw_c")


class _Timers:
    """Wraps CEngine.run and CEngine._run_block to add up the seconds spent in each
    (`s["run"]`, `s["blocks"]`)."""

    def __init__(self):
        self.s = {"run": 0.0, "blocks": 0.0}
        self._saved = engine.CEngine.run, engine.CEngine._run_block
        engine.CEngine.run = self._timed(engine.CEngine.run, "run")
        engine.CEngine._run_block = self._timed(engine.CEngine._run_block, "blocks")

    def _timed(self, method, name: str):
        def timed(eng, *args, **kwargs):
            t = time.perf_counter()
            try:
                return method(eng, *args, **kwargs)
            finally:
                self.s[name] += time.perf_counter() - t

        return timed

    def reset(self) -> None:
        self.s = dict.fromkeys(self.s, 0.0)

    def close(self) -> None:
        engine.CEngine.run, engine.CEngine._run_block = self._saved


def physics_alone(params, state, ctrl: np.ndarray, live: np.ndarray):
    """The three `CEngine` physics workloads on the live environments: name -> callable."""
    eng = params.c_engine
    substeps = params.sim.substeps
    fields = {k: np.asarray(v)[live] for k, v in base.model_fields(state.info).items()}
    start = {k: np.asarray(getattr(state.data, k))[live] for k in engine.STATE_FIELDS}
    ctrl = ctrl[live]
    # the engine's private scratch model and data and its state layout: a profiler may
    # step exactly what CEngine.run steps, minus its float32 conversions
    scratch = eng._scratch[0]
    m, d = scratch.model, scratch.data
    x0 = np.concatenate(
        [
            np.asarray(start[k], np.float64).reshape(len(live), c.stop - c.start)
            for k, c in scratch.state_columns.items()
        ],
        axis=1,
    )
    at_ctrl = scratch.state_columns["ctrl"]

    def engine_f32():
        st = dict(start)
        for t in range(ctrl.shape[1]):
            out, _ = eng.run({**st, "ctrl": ctrl[:, t]}, fields, substeps)
            st = {k: out[k] for k in engine.STATE_FIELDS}

    def set_env(i):
        for name, value in fields.items():
            getattr(m, name)[:] = value[i]

    def engine_f64():
        x = x0.copy()
        for t in range(ctrl.shape[1]):
            x[:, at_ctrl] = ctrl[:, t]
            for i in range(len(live)):
                set_env(i)
                mujoco.mj_setState(m, d, x[i], engine._STATE_SPEC)
                mujoco.mj_step(m, d, substeps)
                mujoco.mj_getState(m, d, x[i], engine._STATE_SPEC)

    def per_env_f64():
        for i in range(len(live)):
            set_env(i)
            mujoco.mj_setState(m, d, x0[i], engine._STATE_SPEC)
            for t in range(ctrl.shape[1]):
                d.ctrl[:] = ctrl[i, t]
                mujoco.mj_step(m, d, substeps)

    def solver_iterations(rounded: tuple[str, ...], envs: int = 64) -> float:
        """MuJoCo's mean solver iterations per substep over the window (the first `envs`
        environments), with the state fields `rounded` through float32 each period."""
        x, iters, substeps_run = x0[:envs].copy(), 0, 0
        columns = [scratch.state_columns[k] for k in rounded]
        for t in range(ctrl.shape[1]):
            x[:, at_ctrl] = ctrl[:envs, t]
            for c in columns:
                x[:, c] = x[:, c].astype(np.float32)
            for i in range(len(x)):
                set_env(i)
                mujoco.mj_setState(m, d, x[i], engine._STATE_SPEC)
                for _ in range(substeps):
                    mujoco.mj_step(m, d)
                    iters += int(d.solver_niter[: max(d.nisland, 1)].sum())
                    substeps_run += 1
                mujoco.mj_getState(m, d, x[i], engine._STATE_SPEC)
        return iters / substeps_run

    work = {"engine_f32": engine_f32, "engine_f64": engine_f64, "per_env_f64": per_env_f64}
    return work, solver_iterations


def bench_row(task, batch: int, steps: int, warmup_steps: int, repeats: int) -> dict:
    params = task.make_params(engine="c", threads=1)
    state, op = start_batch(task, params, batch)
    loop = simulate.lower(task, params, state, op, jnp.int32(steps)).compile()
    state, op = loop(params, state, op, jnp.int32(warmup_steps))  # n_steps is traced
    live = np.flatnonzero(~np.asarray(state.done))
    ctrl = recorded_ctrl(task, params, state, op, steps)
    final, _ = loop(params, state, op, jnp.int32(steps))
    live_steps = int(np.sum(np.asarray(final.step) - np.asarray(state.step)))
    env_steps = {"loop": live_steps} | {w: len(live) * steps for w in WORKLOADS[1:]}
    raw = raw_c_physics(task, params, state, op, steps, threads=1)
    physics, solver_iterations = physics_alone(params, state, ctrl, live)
    work = {
        "loop": lambda: jax.block_until_ready(loop(params, state, op, jnp.int32(steps))),
        **physics,
        "raw_c": raw,
    }
    timers = _Timers()
    samples = {w: [] for w in WORKLOADS}
    parts = {"outside_run": [], "run_bookkeeping": [], "blocks": []}
    try:
        for w in WORKLOADS:  # warm-up
            work[w]()
        for _ in range(repeats):
            for w in WORKLOADS:
                timers.reset()
                t = time.perf_counter()
                work[w]()
                samples[w].append(time.perf_counter() - t)
                if w == "loop":
                    run_s, blocks_s = timers.s["run"], timers.s["blocks"]
                    parts["outside_run"].append(samples[w][-1] - run_s)
                    parts["run_bookkeeping"].append(run_s - blocks_s)
                    parts["blocks"].append(blocks_s)
    finally:
        timers.close()
    per_step = lambda w, s: 1e6 * s / env_steps[w]
    ratios = {
        w: float(
            np.median(
                [
                    per_step(w, a) / per_step("raw_c", r)
                    for a, r in zip(samples[w], samples["raw_c"])
                ]
            )
        )
        for w in WORKLOADS
    }
    return {
        "batch": batch,
        "live_envs": int(len(live)),
        "steps": steps,
        "warmup_steps": warmup_steps,
        "repeats": repeats,
        "env_steps": env_steps,
        "us_per_env_step": {w: per_step(w, float(np.median(s))) for w, s in samples.items()},
        "loop_parts_us_per_env_step": {
            k: per_step("loop", float(np.median(v))) for k, v in parts.items()
        },
        "vs_raw_c": ratios,
        # why engine_f32 is slower than engine_f64: the solver's work from a rounded state
        "solver_iterations_per_substep": {
            "float64_state": solver_iterations(()),
            "float32_state": solver_iterations(engine.STATE_FIELDS),
            "float32_qpos_qvel": solver_iterations(("qpos", "qvel")),
            "float32_warmstart": solver_iterations(("qacc_warmstart",)),
        },
        "samples_s": samples,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="all", choices=("plug", "drawer", "all"))
    ap.add_argument("--batches", default="16,64,256")
    ap.add_argument("--steps", type=int, default=40, help="timed control steps per call")
    ap.add_argument("--warmup-steps", type=int, default=100, help="steps into the episodes")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default="bench/results/engine_parts.json")
    args = ap.parse_args()
    runtime.configure()
    tasks = ("plug", "drawer") if args.task == "all" else (args.task,)
    result = {**run_info("mujoco"), "threads": 1, "protocol": __doc__.split("\n\n")[1], "rows": []}
    print(
        f"{'task':7} {'batch':>5}  "
        + "  ".join(f"{w:>11}" for w in WORKLOADS)
        + "   (us/env-step; x raw C)"
    )
    for name in tasks:
        for batch in [int(b) for b in args.batches.split(",") if b]:
            row = {
                "task": name,
                **bench_row(TASKS[name], batch, args.steps, args.warmup_steps, args.repeats),
            }
            result["rows"].append(row)
            write_result(args.out, result)
            us, x = row["us_per_env_step"], row["vs_raw_c"]
            print(
                f"{name:7} {batch:5}  " + "  ".join(f"{us[w]:6.0f} {x[w]:4.2f}" for w in WORKLOADS)
            )
            p = row["loop_parts_us_per_env_step"]
            it = row["solver_iterations_per_substep"]
            print(
                f"{'':14}loop: task program + glue {p['outside_run']:.0f}, engine bookkeeping "
                f"{p['run_bookkeeping']:.0f}, blocks {p['blocks']:.0f} us/env-step; solver "
                f"iterations a substep {it['float32_state']:.2f} from a float32 state, "
                f"{it['float64_state']:.2f} from float64",
                flush=True,
            )
    write_result(args.out, result, complete=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    os.environ.setdefault("VINEJAX_PIN", "1")
    main()
