"""Where a round of the trained System 2 search spends its time: propose, predict, value.

One round of `vinejax.system2.search` makes up to three model calls per problem: propose
over its B selected leaves (a prefill, then a constrained beam search of EDGE_LEN steps),
predict over the B K kept children (each edge fed after its leaf's prefill, then greedy
node decoding of up to NODE_LEN steps) and value over the same children (one full
forward pass), unless predict gives their values (the trained model's does: then
round_ms leaves value out, timed here all the same).
Each is jitted and vmapped over P problems on its own and timed at the first round's
shapes (the roots' B = 2 leaves, K = 3 children each); the fixed-slot bodies give every
round the same shapes, so a search of M rounds costs about M times the row's round_ms
plus the root's value call.
Rows with and without the cached calls' layer scan unrolled (`Config.unroll_cached`),
per speculative decoding block of predict (`search_models(draft_block=...)`; 1: one
token a decoding call), and with predict fed after propose's prefill of the leaves, as
the search calls it, or reading each child's whole history itself (`--reuse-prefill`).

    python bench/search_parts.py --checkpoint runs/sys2/drawer-full-t05-mix \
        --data runs/eval/drawer_seen --batches 1,1024
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
from common import measure, run_info, write_result
from search import trained, without_context

from vinejax.scene import text
from vinejax.system2 import SearchConfig, decode
from vinejax.system2.tree import extend_paths, gather_paths, init_tree

FRONTIER, WIDTH = 2, 3


def time_round(models, params, held_out, problems: int, budget_s: float) -> dict:
    """Milliseconds of each model call of one round for `problems` problems."""
    cfg = SearchConfig(
        iterations=4,
        frontier=FRONTIER,
        width=WIDTH,
        node_len=text.NODE_LEN,
        edge_len=text.EDGE_LEN,
    )
    roots = jax.tree.map(lambda a: a[jnp.arange(problems) % a.shape[0]], held_out)
    root_leaves = lambda r: gather_paths(
        init_tree(r.node, cfg.capacity, cfg.depth, cfg.edge_len), jnp.zeros(FRONTIER, jnp.int32)
    )
    paths = jax.jit(jax.vmap(root_leaves))(roots)
    key = jax.random.key(0)
    propose = jax.jit(jax.vmap(lambda p, r, a: models.propose(p, key, r, a), (None, 0, 0)))
    proposed = propose(params, roots, paths)
    leaf = jnp.repeat(jnp.arange(FRONTIER), WIDTH)
    rank = jnp.tile(jnp.arange(WIDTH), FRONTIER)
    parents = jax.tree.map(lambda x: x[:, leaf], paths)
    edge = proposed[0][:, leaf, rank]
    # as the search calls it: with propose's context where it gives one
    context = (proposed[4], leaf) if len(proposed) == 5 else ()
    axes = (None, 0, 0, 0) + ((0, None) if context else ())
    predict = jax.jit(jax.vmap(models.predict, axes))
    predict_args = (params, roots, parents, edge, *context)
    predicted = predict(*predict_args)
    ids = jnp.arange(FRONTIER * WIDTH) + 1
    children = jax.vmap(lambda a, e, n: extend_paths(a, e, n, ids))(parents, edge, predicted[0])
    value = jax.jit(jax.vmap(models.value, (None, 0, 0)))
    row = {"batch": problems}
    for name, fn, args in (
        ("propose", propose, (params, roots, paths)),
        ("predict", predict, predict_args),
        ("value", value, (params, roots, children)),
    ):
        timing = measure(fn, *args, budget_s=budget_s)
        row[f"{name}_ms"] = 1e3 * timing.median_s
        row[f"{name}_timing"] = timing.to_json()
    # the search makes no value call for the children when predict gives their V
    row["value_in_round"] = len(predicted) < 3
    row["round_ms"] = row["propose_ms"] + row["predict_ms"]
    row["round_ms"] += row["value_ms"] if row["value_in_round"] else 0.0
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a System 2 training run")
    ap.add_argument("--data", required=True, help="its dataset (the held-out problems)")
    ap.add_argument("--batches", default="1,1024", help="problems per call")
    ap.add_argument("--budget-s", type=float, default=2.0, help="timing seconds per call")
    ap.add_argument("--unroll", default="off,on", help="Config.unroll_cached settings")
    ap.add_argument("--draft-blocks", default="1,4", help="predict's tokens a decoding call")
    ap.add_argument(
        "--reuse-prefill",
        default="on",
        help="predict after propose's prefill (on) or reading the whole history (off)",
    )
    ap.add_argument("--out", default="bench/results/search_system2_parts.json")
    args = ap.parse_args()
    train_cfg, params, stats, task, held_out = trained(args.checkpoint, args.data)
    result = {
        **run_info(),
        "setup": {
            "checkpoint": args.checkpoint,
            "data": args.data,
            "frontier": FRONTIER,
            "width": WIDTH,
            "node_len": text.NODE_LEN,
            "edge_len": text.EDGE_LEN,
        },
        "rows": [],
    }
    print(
        f"{'unroll':>6} {'draft':>5} {'reuse':>5} {'batch':>6} {'propose ms':>11} "
        f"{'predict ms':>11} {'value ms':>9}"
    )
    blocks = [int(b) for b in args.draft_blocks.split(",")]
    settings = [
        (unroll == "on", block, reuse == "on")
        for unroll in args.unroll.split(",")
        for block in blocks
        for reuse in args.reuse_prefill.split(",")
    ]
    for unroll, block, reuse in settings:
        model_cfg = dataclasses.replace(train_cfg.model, unroll_cached=unroll)
        models = decode.search_models(model_cfg, task, WIDTH, stats, draft_block=block)
        models = models if reuse else without_context(models)
        for problems in (int(b) for b in args.batches.split(",")):
            row = {
                "unroll_cached": unroll,
                "draft_block": block,
                "reuse_prefill": reuse,
                **time_round(models, params, held_out, problems, args.budget_s),
            }
            print(
                f"{unroll!s:>6} {block:5d} {reuse!s:>5} {problems:6d} {row['propose_ms']:11.2f} "
                f"{row['predict_ms']:11.2f} {row['value_ms']:9.2f}",
                flush=True,
            )
            result["rows"].append(row)
            write_result(args.out, result)
    write_result(args.out, result, complete=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
