"""The drawer task's physics: every strategy against every distractor, many episodes.

For each (strategy, distractor), >= 256 scripted episodes cycling through the seen
configurations with that distractor (both targets, three placements), operator
profiles and seeds. Writes bench/results/drawer_strategies.json.

    python bench/drawer_strategies.py
    python bench/drawer_strategies.py --quick      # a CPU smoke test
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import run_info

from vinejax import io
from vinejax.data import collect
from vinejax.data import operators as ops
from vinejax.envs import base, drawer


def run(params, strategy: str, distractor: str, n: int, key, configs) -> dict:
    cfgs = [c for c in configs if f"/{distractor}/" in c or c.endswith(f"/{distractor}")]
    ids = jnp.array([drawer.CONFIG_NAMES.index(c) for c in cfgs], jnp.int32)[
        jnp.arange(n) % len(cfgs)
    ]
    profiles = (jnp.arange(n, dtype=jnp.int32) // len(cfgs)) % len(ops.PROFILE_NAMES)
    plan, plan_len = drawer.plan(strategy)
    out, _ = collect.rollout(
        drawer,
        params,
        jax.random.split(key, n),
        ids,
        profiles,
        jnp.broadcast_to(plan, (n,) + plan.shape),
        jnp.full(n, plan_len, jnp.int32),
        params.max_steps,
    )
    success = np.asarray(out.success)
    cause = np.asarray(out.cause)  # one exclusive cause per failed episode
    return {
        "strategy": strategy,
        "distractor": distractor,
        "success_rate": float(success.mean()),
        "n": int(success.size),
        "failure_causes": {
            c: int((cause == i).sum()) for i, c in enumerate(base.failure_causes(drawer.TASK))
        },
        "configs": cfgs,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--unseen", action="store_true", help="also the unseen distractors")
    args = ap.parse_args()
    n = 4 if args.quick else args.n
    params = drawer.make_params()
    rows = []
    t = time.perf_counter()
    distractors = ["box", "can"] + (["bowl", "mug"] if args.unseen else [])
    configs = drawer.SEEN + (drawer.UNSEEN if args.unseen else ())
    for i, (distractor, strategy) in enumerate(
        (d, s) for d in distractors for s in drawer.STRATEGIES
    ):
        row = run(
            params, strategy, distractor, n, jax.random.fold_in(jax.random.key(0), i), configs
        )
        rows.append(row)
        print(
            f"{strategy:6} {distractor:5} {row['success_rate']:.3f}  n={row['n']}  "
            f"{row['failure_causes']}",
            flush=True,
        )
    result = {**run_info("mujoco", "mujoco-mjx"), "rows": rows, "seconds": time.perf_counter() - t}
    out = f"bench/results/drawer_strategies{'_quick' if args.quick else ''}.json"
    io.atomic_write_json(out, result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
