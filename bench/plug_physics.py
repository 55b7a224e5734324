"""The plug task's physics, measured with the scripted operator over many episodes.

grasp:  grasp-and-lift of each charger, held for 3 s (bench/results/grasp.json);
orders: every insertion order on the 3-socket strips, >= 256 episodes each
        (bench/results/plug_orders.json), plus the 2-socket orders.
Episodes cycle through configurations, operator profiles and seeds.

    python bench/plug_physics.py               # 256 per object / per order
    python bench/plug_physics.py --quick       # a CPU smoke test
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import run_info

from vinejax import io
from vinejax.data import collect
from vinejax.data import operators as ops
from vinejax.envs import base, plug

HOLD_S = 3.0
LIFT_MIN = 0.06  # m above the starting height, throughout the hold


def _episodes(configs, plan, plan_len, n, key):
    """Rollout inputs for n episodes cycling through configs and operator profiles."""
    ids = jnp.array([plug.CONFIG_NAMES.index(c) for c in configs], jnp.int32)[
        jnp.arange(n) % len(configs)
    ]
    profiles = (jnp.arange(n, dtype=jnp.int32) // len(configs)) % len(ops.PROFILE_NAMES)
    plans = jnp.broadcast_to(plan, (n,) + plan.shape)
    return jax.random.split(key, n), ids, profiles, plans, jnp.full(n, plan_len, jnp.int32)


def grasp_hold(params, n: int, key) -> dict:
    ctrl_dt = params.sim.ctrl_dt
    grasp_s = (
        sum(d for _, _, d in ops.PHASES[ops.GRASP])
        * max(p.slowness for p in ops.PROFILES.values())
        * 1.25
    )
    hold_steps = int(round(HOLD_S / ctrl_dt))
    n_steps = int(np.ceil(grasp_s / ctrl_dt)) + hold_steps
    per_object = {}
    for obj, name in enumerate(plug.CHARGERS):
        configs = [
            c
            for c in plug.SEEN
            if name in plug.config_table()[plug.CONFIG_NAMES.index(c)].instructed
        ]
        plan = jnp.zeros((2, 3), jnp.int32).at[0].set(jnp.array([ops.GRASP, obj, 0]))
        inputs = _episodes(configs, plan, 1, n, jax.random.fold_in(key, obj))
        out, traj = collect.rollout(plug, params, *inputs, n_steps, record=True)
        z = plug.object_position(traj.obs, obj)[..., 2]  # [n, T]
        lifted = jnp.all(z[:, -hold_steps:] > z[:, :1] + LIFT_MIN, axis=1)
        grasped_before_hold = jnp.argmax(traj.edge >= 1, axis=1) <= n_steps - hold_steps
        held = lifted & grasped_before_hold & (out.edges_done >= 1) & ~out.failure
        per_object[name] = float(jnp.mean(held))
    rate = float(np.mean(list(per_object.values())))
    return {
        "hold_rate": rate,
        "n": n * len(plug.CHARGERS),
        "n_per_object": n,
        "hold_s": HOLD_S,
        "per_object": per_object,
    }


def orders(params, n: int, key, sockets: int) -> list[dict]:
    configs = [
        c for c in plug.SEEN if plug.config_table()[plug.CONFIG_NAMES.index(c)].n_sockets == sockets
    ]
    rows = []
    groups = {}
    for c in configs:
        instructed = plug.config_table()[plug.CONFIG_NAMES.index(c)].instructed
        for order in itertools.permutations(instructed):
            groups.setdefault(order, []).append(c)
    for order, cfgs in groups.items():
        plan, plan_len = plug.plan(order, sockets)
        inputs = _episodes(
            cfgs, plan, plan_len, n, jax.random.fold_in(key, 1000 * sockets + len(rows))
        )
        out, _ = collect.rollout(plug, params, *inputs, params.max_steps)
        succ = np.asarray(out.success)
        cause = np.asarray(out.cause)  # one exclusive cause per failed episode
        rows.append(
            {
                "order": ">".join(order),
                "success_rate": float(succ.mean()),
                "n": int(succ.size),
                "failure_causes": {
                    c: int((cause == i).sum()) for i, c in enumerate(base.failure_causes(plug.TASK))
                },
                "configs": cfgs,
            }
        )
        print(
            f"  {sockets}-socket {rows[-1]['order']:34} {rows[-1]['success_rate']:.3f}  n={rows[-1]['n']}  "
            f"{rows[-1]['failure_causes']}",
            flush=True,
        )
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--what", default="grasp,orders")
    args = ap.parse_args()
    n = 4 if args.quick else args.n
    suffix = "_quick" if args.quick else ""
    params = plug.make_params()
    info = run_info("mujoco", "mujoco-mjx")
    key = jax.random.key(0)
    if "grasp" in args.what:
        t = time.perf_counter()
        res = {**info, **grasp_hold(params, n, key)}
        print(
            f"grasp-and-lift hold rate {res['hold_rate']:.3f} over {res['n']} ({res['per_object']}) "
            f"in {time.perf_counter() - t:.0f} s"
        )
        io.atomic_write_json(f"bench/results/grasp{suffix}.json", res)
    if "orders" in args.what:
        t = time.perf_counter()
        res = {
            **info,
            "orders": orders(params, n, key, 3),
            "two_socket_orders": orders(params, n, key, 2),
        }
        print(f"orders in {time.perf_counter() - t:.0f} s")
        io.atomic_write_json(f"bench/results/plug_orders{suffix}.json", res)


if __name__ == "__main__":
    main()
