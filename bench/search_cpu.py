"""Planning with a trained System 2 model on the CPU: latency of one search at K = 3 and
the plans' true success against the best path of their configuration (regret).

    python bench/search_cpu.py --task plug --run runs/sys2/plug-full \\
        --data runs/data/plug --truth eval/results/truth_plug_seen.json

Problems: held-out episodes of the run's dataset (its validation split), the first
--per-config of each configuration; each problem is (n_0, instruction, s0) of the
episode. The search is `vinejax.system2.search` with the model adapters of
`system2/decode.py` (constrained beam proposals with the gripper preconditions unless
--no-preconditions, greedy world model under the node grammar, learned V; the variant of
the run), M rounds of B leaves x K children, max depth = the longest plan
plus `<done>`, the rounds unrolled (--loop; each round's model calls shaped to the tree's
depth). Latency: one problem, jitted, `common.measure` (median of the timed calls after a
compiling and a warm-up call); --compare-loops times the other loop between them and
compares the two loops' trees. Regret: `eval.planning` against level-1
ground truth; a plan that follows no path of its configuration is executed as it stands
by the scripted operators (--n fresh episodes, --engine); `regret_floor` is what the
table's own noise makes of a planner that always takes its best path
(`planning.regret_floor`).

The result file keeps one entry per family (a run replaces its family's entry; with
--keep-runs, only its own: several training seeds of one family in one file), each with
the commit, date and device of the run that made it (`run_info`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np
from common import REPO, measure, run_info, write_result

sys.path.insert(0, str(REPO))

from eval import planning  # noqa: E402
from eval import system2 as E  # noqa: E402
from eval.truth import read_table  # noqa: E402
from vinejax.data import datasets  # noqa: E402
from vinejax.envs import registry  # noqa: E402
from vinejax.scene import text  # noqa: E402
from vinejax.system2 import SearchConfig, decode, search, search_batch, variants  # noqa: E402


def problems(ds: datasets.Dataset, episodes, per_config: int) -> np.ndarray:
    """The first per_config episodes (of `episodes`) of each configuration."""
    cfg = ds.episodes.config_id[episodes]
    return np.concatenate([episodes[cfg == c][:per_config] for c in np.unique(cfg)])


def main(argv=None) -> int:
    from vinejax import runtime

    runtime.configure()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", choices=registry.names(), required=True)
    ap.add_argument("--run", required=True, help="training run directory (checkpoint)")
    ap.add_argument("--data", required=True, help="the dataset the run was trained on")
    ap.add_argument("--truth", required=True, help="level-1 truth table (eval.truth)")
    ap.add_argument("--k", type=int, default=3, help="K, children kept per leaf")
    ap.add_argument("--iterations", type=int, default=8, help="M rounds")
    ap.add_argument("--frontier", type=int, default=2, help="B leaves per round")
    ap.add_argument("--alpha", type=float, default=0.5)
    ap.add_argument("--per-config", type=int, default=4, help="problems per configuration")
    ap.add_argument(
        "--no-preconditions",
        action="store_true",
        help="edge masks without the gripper preconditions (decode.edge_candidates)",
    )
    ap.add_argument(
        "--min-edge-prob",
        type=float,
        default=decode.PLAN_MIN_EDGE_PROB,
        help="proposals below this P(e | path) are dropped, all but the best (decode.search_models)",
    )
    ap.add_argument(
        "--loop",
        choices=("fori", "unrolled"),
        default="unrolled",
        help="the M rounds in a lax.fori_loop, or unrolled with each round's model calls "
        "shaped to the tree's depth (SearchConfig.unroll: faster, longer compile)",
    )
    ap.add_argument(
        "--compare-loops",
        action="store_true",
        help="also time the other loop, in alternation, and compare the two loops' trees",
    )
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--n", type=int, default=48, help="episodes per simulated off-path plan")
    ap.add_argument("--engine", choices=("mjx", "c"), default="c", help="for off-path plans")
    ap.add_argument("--out", default=str(REPO / "bench/results/search_cpu.json"))
    ap.add_argument(
        "--keep-runs",
        action="store_true",
        help="keep the family's entries of other runs (replace only this run's)",
    )
    args = ap.parse_args(argv)

    task = registry.get(args.task)
    ds = datasets.load(args.data)
    if ds.task.name != task.name:
        ap.error(f"--data {args.data} holds {ds.task.name} episodes, not {task.name}")
    # the run must have trained on this dataset (else its held-out episodes are not held
    # out), and the truth table must be of this family, engine and simulation code
    cfg, params, stats, metrics = E.load_run(args.run, ds)
    truth = read_table(args.truth, task.name, ds.manifest["info"]["engine"])
    episodes = problems(ds, E.training.split_episodes(ds, cfg)[1], args.per_config)
    depth = int(ds.episodes.plan_len.max()) + 1  # the plan and its <done>
    search_cfg = variants.search_config(
        cfg.variant,
        SearchConfig(
            iterations=args.iterations,
            frontier=args.frontier,
            width=args.k,
            node_len=text.NODE_LEN,
            edge_len=text.EDGE_LEN,
            alpha=args.alpha,
            max_depth=depth,
            unroll=args.loop == "unrolled",
        ),
    )
    preconditions = not args.no_preconditions
    models = decode.search_models(
        cfg.model,
        task,
        search_cfg.num_proposals,
        stats,
        params=params,
        preconditions=preconditions,
        min_edge_prob=args.min_edge_prob,
    )
    rts = planning.roots(ds, episodes)
    one = jax.tree.map(lambda a: a[0], rts)
    key, keys = jax.random.key(0), jax.random.split(jax.random.key(1), len(episodes))
    single = lambda c: jax.jit(lambda m, r, k: search(m, r, k, c)[0])
    other_cfg = dataclasses.replace(search_cfg, unroll=not search_cfg.unroll)
    between = None
    if args.compare_loops:
        other = single(other_cfg)
        between = lambda: jax.block_until_ready(other(models, one, key))
    timing = measure(single(search_cfg), models, one, key, repeats=args.repeats, between=between)
    batch = lambda c: jax.jit(lambda m, r, k: search_batch(m, r, k, c))
    plans, tree = batch(search_cfg)(models, rts, keys)
    loops = None
    if args.compare_loops:
        other_plans, other_tree = batch(other_cfg)(models, rts, keys)
        same = lambda a, b: all(map(np.array_equal, jax.tree.leaves(a), jax.tree.leaves(b)))
        loops = {
            "other_unroll": other_cfg.unroll,
            "other_median_s": float(np.median(timing.between_s)),
            "other_samples_s": list(timing.between_s),
            "ratio_other_over_this": float(np.median(timing.between_s)) / timing.median_s,
            "plans_identical": same(plans, other_plans),
            "tree_tokens_identical": same(
                (tree.node_tokens, tree.edge_tokens, tree.parent),
                (other_tree.node_tokens, other_tree.edge_tokens, other_tree.parent),
            ),
            "tree_value_max_abs_diff": float(np.max(np.abs(tree.value - other_tree.value))),
        }
    rows = planning.plan_rows(task, ds, episodes, plans, truth)
    env = task.make_params(engine=args.engine)
    rows = planning.simulate_off_path(task, env, rows, truth, args.n, jax.random.key(2))
    per_config = {}
    for r in rows:
        per_config.setdefault(r["config"], []).append(r["regret"])
    floors = {c: planning.regret_floor(truth[c]) for c in per_config}
    entry = {
        "family": task.name,
        "variant": variants.variant(cfg.variant).name.title(),
        "tau_e": cfg.loss.tau,
        "run": args.run,
        "train_seed": cfg.seed,
        "train_time_s": metrics.get("train_time_s"),
        "search": dataclasses.asdict(search_cfg),
        "preconditions": preconditions,
        "min_edge_prob": args.min_edge_prob,
        "latency_one_problem_s": timing.median_s,
        "compile_s": timing.compile_s,
        "timing": timing.to_json(),
        "loops": loops,
        "problems": len(rows),
        "mean_regret": float(np.mean([r["regret"] for r in rows])),
        "mean_success": float(np.mean([r["success"] for r in rows])),
        "mean_best_success": float(np.mean([r["best_success"] for r in rows])),
        "incomplete_rate": float(np.mean([not r["complete"] for r in rows])),
        "off_path_rate": float(np.mean([r["path"] is None for r in rows])),
        "regret_per_config": {c: float(np.mean(v)) for c, v in per_config.items()},
        # what the truth table's noise alone makes of a planner that always picks the best
        "regret_floor": float(np.mean([floors[r["config"]] for r in rows])),
        "truth": args.truth,
        "truth_n": sorted({r["n"] for c in truth.values() for r in c.values()}),
        "plans": rows,
    }
    out = Path(args.out)
    old = json.loads(out.read_text()) if out.exists() else {}
    info = run_info()
    # each family's entry keeps the stamp of the run that made it
    entry["run_info"] = {k: info.get(k) for k in ("git", "date", "device", "versions")}
    mine = lambda f: f["family"] == task.name and (not args.keep_runs or f["run"] == args.run)
    kept = [f for f in old.get("families", []) if not mine(f)]
    result = {**info, "families": kept + [entry]}
    write_result(out, result, complete=True)
    print(
        f"{task.name}: one problem at K={args.k} {1e3 * timing.median_s:.0f} ms (median of "
        f"{len(timing.samples_s)}, compile {timing.compile_s:.1f} s); {len(rows)} problems: "
        f"plan success {entry['mean_success']:.3f}, best {entry['mean_best_success']:.3f}, "
        f"regret {entry['mean_regret']:.3f} (floor {entry['regret_floor']:.3f}), "
        f"incomplete {entry['incomplete_rate']:.2f}, off-path {entry['off_path_rate']:.2f}"
    )
    if loops is not None:
        print(
            f"unroll={loops['other_unroll']}: {1e3 * loops['other_median_s']:.0f} ms "
            f"({loops['ratio_other_over_this']:.2f}x); plans identical {loops['plans_identical']}, "
            f"tree values within {loops['tree_value_max_abs_diff']:.1e}"
        )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
