"""Tree-search latency and plans/s: vinejax.system2.search against mctx.gumbel_muzero_policy.

The comparison is batched best-first search against sequential MCTS at equal tree size:
vinejax runs M rounds of B leaves x K children (1 + M B K nodes, one model call per
round over all B or B K rows of a problem); mctx runs S = M B K simulations over K
actions, one expansion each (1 + S nodes, one row per call and problem). Equal tree
size is not equal model work: mctx asks for proposals at every expanded node, vinejax
once per selected leaf, so every row records model rows per search (and FLOPs for the
transformer) and the ratios are given raw and per unit of work (`model_rows`):

    vinejax  propose M B,      predict M B K,  value 1 + M B K
    mctx     propose 1 + S,    predict S,      value 1 + S

(value 1 for both with the trained model, whose predict gives the children's V).

Loops: "vinejax" runs its rounds in a lax.fori_loop, "vinejax_unrolled" with
SearchConfig.unroll=True; "mctx" runs its simulations in mctx's default fori_loop,
"mctx_unrolled" passes an unrolled one as `loop_fn`; inside a simulation mctx's descent
and backup are data-dependent lax.while_loops either way (mctx has no option for them).

Models:
  null         hashes of the tokens: the cost of the tree machinery alone.
  transformer  vinejax.system2.standin, a small random-weight System 2 stand-in (bf16 on
               GPU) reading the whole path as a right-aligned row of a few hundred tokens;
               with --checkpoint RUN --data DIR, the trained System 2 model of that run
               instead (`system2/decode.py`'s adapters), its problems the held-out episodes
               of the dataset (n_0, instruction, s0), repeated to the batch.
Transformer searches run over problem chunks (lax.map) of the same size on both sides:
the most problems whose largest vinejax call (B K rows) fits --max-rows rows.

compile_s is compile only (`common.COMPILE_S`); every timed sample is kept. Each row is
stamped with its device, date, commit and setup; --append refuses a file from another card.

    python bench/search.py            # full sweep on the default device
    python bench/search.py --quick    # tiny shapes, a CPU smoke test
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import sys
from pathlib import Path as FilePath

import jax
import jax.numpy as jnp
from common import REPO, measure, run_info, write_result

from vinejax import io, nn
from vinejax.scene import text
from vinejax.system2 import Path, SearchConfig, SearchModels, SearchRoot, decode, search_batch
from vinejax.system2.standin import Shapes, StandIn, flops_per_row, init_stand_in, stand_in_models
from vinejax.system2.tree import extend_paths

IMPLS = ("vinejax", "vinejax_unrolled", "mctx", "mctx_unrolled")
SEEDS = {"params": 0, "roots": 1, "search": 2}
FULL_SHAPES = Shapes(instruction=32, state=16, node=48, edge=6, vocab=512)
QUICK_SHAPES = Shapes(instruction=6, state=4, node=8, edge=3, vocab=64)
COMPARISON = (
    "batched best-first search (vinejax: M rounds x B leaves x K children, one model call "
    "per round over the batch) against sequential MCTS (mctx gumbel_muzero_policy: "
    "S = M*B*K simulations, one expansion each) at equal tree size (1 + M*B*K nodes); "
    "equal tree size is not equal model work, see model_rows and the work-normalised ratios"
)
LOOPS = {
    "vinejax": "lax.fori_loop over the M rounds (SearchConfig.unroll=False)",
    "vinejax_unrolled": "the M rounds unrolled (SearchConfig.unroll=True)",
    "mctx": "mctx's lax.fori_loop over simulations; descent and backup are lax.while_loops",
    "mctx_unrolled": "simulations unrolled via loop_fn; descent and backup stay "
    "data-dependent lax.while_loops (mctx has no option for them)",
}


def make_roots(key, shapes: Shapes, batch: int) -> SearchRoot:
    ka, kb, kc = jax.random.split(key, 3)
    tokens = lambda k, n: jax.random.randint(k, (batch, n), 3, shapes.vocab, jnp.int32)
    return SearchRoot(
        node=tokens(ka, shapes.node),
        instruction=tokens(kb, shapes.instruction),
        state=tokens(kc, shapes.state),
    )


def last_node(path: Path) -> jax.Array:
    """int[n, L]: the last node of each path."""
    return jnp.take_along_axis(path.nodes, path.length[:, None, None], axis=1)[:, 0]


# ----------------------------------------------------------------------------- null models


def null_models(shapes: Shapes, proposals: int) -> SearchModels:
    """Cheap deterministic functions of the tokens (the same interface as System 2)."""
    v = shapes.vocab

    def propose(params, key, root, path):
        h = jnp.sum(last_node(path), -1) + path.length  # [n]
        j = jnp.arange(proposals)
        edges = (h[:, None, None] + 7 * j[:, None] + jnp.arange(shapes.edge)) % (v - 3) + 3
        prob = ((h[:, None] * 31 + j) % 97 + 1).astype(jnp.float32) / 98.0
        return edges, prob, (h[:, None] + j) % 11 == 0

    def predict(params, root, path, edge):
        h = jnp.sum(last_node(path), -1) * 17 + jnp.sum(edge, -1)
        node = (h[:, None] + 13 * jnp.arange(shapes.node)) % (v - 3) + 3
        return node, h % 13 == 0

    def value(params, root, path):
        return (jnp.sum(last_node(path), -1) % 101).astype(jnp.float32) / 100.0

    return SearchModels(propose, predict, value)


# ----------------------------------------------------------------------------- searches


def vinejax_search(models: SearchModels, cfg: SearchConfig):
    """(params, roots [P], key) -> (plans, tree): one jitted vinejax search over P problems."""

    def run(params, roots, key):
        keys = jax.random.split(key, roots.node.shape[0])
        return search_batch(dataclasses.replace(models, params=params), roots, keys, cfg)

    return run


def without_context(models: SearchModels) -> SearchModels:
    """The models with propose's context dropped: predict then reads each child's whole
    history itself (the baseline of `--reuse-prefill off`)."""
    return dataclasses.replace(models, propose=lambda *a: models.propose(*a)[:4])


def mctx_search(models: SearchModels, cfg: SearchConfig):
    """(params, roots [P], key) -> PolicyOutput: gumbel MuZero with the same model calls.

    cfg.unroll unrolls mctx's loop over simulations (its `loop_fn`); the descent and the
    backup inside a simulation stay data-dependent `lax.while_loop`s.

    A node's embedding is its path (so history-conditioned models see what they see in
    vinejax) plus its K proposals; an action picks one proposal. Terminal edges and
    predicted failures get discount 0; values come from the value model, rewards are 0.
    """
    import mctx

    k, sims = cfg.width, cfg.iterations * cfg.frontier * cfg.width
    one = lambda x: jax.tree.map(lambda y: y[None], x)  # a model call on a batch of one path

    def calls(fn, params, roots, *batched):
        return jax.vmap(lambda r, *xs: jax.tree.map(lambda y: y[0], fn(params, r, *map(one, xs))))(
            roots, *batched
        )

    def propose(params, roots, path, key):
        """(edges, logits, done, valid) of each path's proposals. An invalid one (the
        model's mask, or a non-finite probability, as vinejax reads them) is masked at the
        root (`invalid_actions`); below it mctx has no mask, so it gets logit -1e9 (not
        -inf: a node with no valid proposal would make mctx's softmax NaN)."""
        keys = jax.random.split(key, roots.node.shape[0])
        out = jax.vmap(
            lambda r, p, kk: jax.tree.map(lambda y: y[0], models.propose(params, kk, r, one(p))[:4])
        )(roots, path, keys)
        edges, prob, done = out[:3]
        valid = (out[3] if len(out) == 4 else True) & jnp.isfinite(prob)
        logits = jnp.where(valid, jnp.log(jnp.clip(prob, 0.0, 1.0) + 1e-9), -1e9)
        return edges, logits, done, valid

    def recurrent_fn(params, key, action, embedding):
        model_params, roots = params
        path, edges, done = embedding
        rows = jnp.arange(action.shape[0])
        edge, is_done = edges[rows, action], done[rows, action]
        out = calls(models.predict, model_params, roots, path, edge)
        node, failure = out[:2]
        ids = jnp.full(action.shape, -1, jnp.int32)  # mctx keeps its own node indices
        child = extend_paths(path, edge, node, ids)
        # predict's own value where it gives one, as vinejax's search takes it
        value = out[2] if len(out) == 3 else calls(models.value, model_params, roots, child)
        value = jnp.where(failure, 0.0, value)
        next_edges, logits, next_done, _ = propose(model_params, roots, child, key)
        out = mctx.RecurrentFnOutput(
            reward=jnp.zeros_like(value),
            discount=jnp.where(is_done | failure, 0.0, 1.0),
            prior_logits=logits,
            value=value,
        )
        return out, (child, next_edges, next_done)

    def run(params, roots, key):
        n, d = roots.node.shape[0], cfg.depth
        path = Path(
            nodes=jnp.zeros((n, d + 1, cfg.node_len), jnp.int32).at[:, 0].set(roots.node),
            edges=jnp.zeros((n, d, cfg.edge_len), jnp.int32),
            length=jnp.zeros((n,), jnp.int32),
            node_ids=jnp.full((n, d + 1), -1, jnp.int32).at[:, 0].set(0),
        )
        key_root, key_search = jax.random.split(key)
        edges, logits, done, valid = propose(params, roots, path, key_root)
        root = mctx.RootFnOutput(
            prior_logits=logits,
            value=calls(models.value, params, roots, path),
            embedding=(path, edges, done),
        )
        return mctx.gumbel_muzero_policy(
            (params, roots),
            key_search,
            root,
            recurrent_fn,
            num_simulations=sims,
            max_depth=d,
            max_num_considered_actions=k,
            invalid_actions=~valid,
            loop_fn=functools.partial(jax.lax.fori_loop, unroll=True)
            if cfg.unroll
            else jax.lax.fori_loop,
        )

    return run


def chunked(run, batch: int, chunk: int):
    """Runs `run` over problem chunks of at most `chunk` (sequentially, with lax.map)."""
    if batch <= chunk:
        return run
    if batch % chunk:
        raise ValueError(f"batch={batch} is not a multiple of the chunk size {chunk}")

    def go(params, roots, key):
        split = jax.tree.map(lambda x: x.reshape(batch // chunk, chunk, *x.shape[1:]), roots)
        keys = jax.random.split(key, batch // chunk)
        return jax.lax.map(lambda rk: run(params, *rk), (split, keys))

    return go


# ----------------------------------------------------------------------------- work and timing


def model_rows(impl: str, cfg: SearchConfig, predict_values: bool = False) -> dict[str, int]:
    """Rows each model call runs per problem and search, as executed (static shapes);
    predict_values: predict gives the children's values (only the root's is a value call)."""
    b, k, m = cfg.frontier, cfg.width, cfg.iterations
    if impl.startswith("vinejax"):
        rows = {"propose": m * b, "predict": m * b * k, "value": 1 + m * b * k}
    else:
        sims = m * b * k
        rows = {"propose": 1 + sims, "predict": sims, "value": 1 + sims}
    if predict_values:
        rows["value"] = 1
    return {**rows, "total": sum(rows.values())}


def search_chunk(model: str, batch: int, cfg: SearchConfig, max_rows: int) -> int:
    """Problems per lax.map step, the same for every impl: all of them for the null model."""
    if model == "null":
        return batch
    chunk = max(1, min(batch, max_rows // cfg.children_per_round))
    while batch % chunk:
        chunk -= 1
    return chunk


@functools.cache
def trained(run: str, data: str):
    """(TrainConfig, params, s0 stats, task, SearchRoots [P] of held-out episodes) of a
    training run and its dataset."""
    from vinejax.data import datasets
    from vinejax.envs import registry

    sys.path.insert(0, str(REPO))
    from eval import planning
    from eval import system2 as E

    cfg, params, stats, _ = E.load_run(run)
    ds = datasets.load(data)
    held_out = E.training.split_episodes(ds, cfg)[1]
    return cfg, params, stats, registry.get(ds.manifest["task"]), planning.roots(ds, held_out)


def bench_row(impl: str, model: str, k: int, batch: int, args, shapes: Shapes) -> dict:
    real = model == "transformer" and args.checkpoint is not None
    cfg = SearchConfig(
        iterations=args.iterations,
        frontier=args.frontier,
        width=k,
        node_len=text.NODE_LEN if real else shapes.node,
        edge_len=text.EDGE_LEN if real else shapes.edge,
        unroll=impl.endswith("_unrolled"),
    )
    rows = model_rows(impl, cfg, predict_values=real)
    roots = make_roots(jax.random.key(SEEDS["roots"]), shapes, batch)
    if model == "null":
        models, params, flops = null_models(shapes, k), None, None
    elif real:
        train_cfg, params, stats, task, held_out = trained(args.checkpoint, args.data)
        model_cfg = train_cfg.model
        if args.unroll_layers is not None:
            model_cfg = dataclasses.replace(model_cfg, unroll_cached=args.unroll_layers == "on")
        models = decode.search_models(model_cfg, task, k, stats, draft_block=args.draft_block)
        if args.reuse_prefill == "off":
            models = without_context(models)
        flops = None
        idx = jnp.arange(batch) % held_out.node.shape[0]
        roots = jax.tree.map(lambda a: a[idx], held_out)
    else:
        stand_in = StandIn(args.lm, shapes, cfg.depth, k, args.dtype)
        models = stand_in_models(stand_in)
        params = jax.jit(init_stand_in, static_argnums=1)(jax.random.key(SEEDS["params"]), stand_in)
        per_row = flops_per_row(stand_in)
        flops = sum(rows[c] * per_row[c] for c in per_row)
    unroll_cached = model_cfg.unroll_cached if real else None
    chunk = search_chunk(model, batch, cfg, args.max_rows)
    run = (vinejax_search if impl.startswith("vinejax") else mctx_search)(models, cfg)
    fn = jax.jit(chunked(run, batch, chunk))
    timing = measure(
        fn,
        params,
        roots,
        jax.random.key(SEEDS["search"]),
        repeats=args.repeats,
        budget_s=args.budget_s,
    )
    latency = timing.median_s
    return {
        "impl": impl,
        "model": model,
        "k": k,
        "batch": batch,
        "expansions": cfg.iterations * cfg.frontier * k,
        "tree_nodes": cfg.capacity,
        "model_rows": rows,
        "model_flops": flops,
        "latency_ms": 1e3 * latency,
        "plans_per_s": batch / latency,
        "compile_s": timing.compile_s,
        "runs": len(timing.samples_s),
        "chunk": chunk,
        "unroll_cached": unroll_cached,
        "draft_block": args.draft_block if real else None,
        "reuse_prefill": args.reuse_prefill == "on" if real else None,
        "timing": timing.to_json(),
    }


def ratios(rows: list[dict]) -> list[dict]:
    """mctx over vinejax at equal (model, K, batch), raw and per unit of model work.

    per_row: (mctx latency / mctx rows) / (vinejax latency / vinejax rows) per problem;
    per_flop likewise with FLOPs (transformer only). Above 1: vinejax is faster.
    """
    timed = {(r["impl"], r["model"], r["k"], r["batch"]): r for r in rows if "latency_ms" in r}
    out = []
    for (impl, model, k, batch), v in sorted(timed.items()):
        if not impl.startswith("vinejax"):
            continue
        loop = impl.removeprefix("vinejax")
        for other in dict.fromkeys(("mctx" + loop, "mctx")):
            m = timed.get((other, model, k, batch))
            if m is None:
                continue
            raw = m["latency_ms"] / v["latency_ms"]
            row_work = m["model_rows"]["total"] / v["model_rows"]["total"]
            flop_work = m["model_flops"] / v["model_flops"] if v["model_flops"] else None
            out.append(
                {
                    "vinejax": impl,
                    "mctx": other,
                    "model": model,
                    "k": k,
                    "batch": batch,
                    "latency": raw,
                    "work_rows": row_work,
                    "per_row": raw / row_work,
                    "work_flops": flop_work,
                    "per_flop": None if flop_work is None else raw / flop_work,
                }
            )
    return out


# ----------------------------------------------------------------------------- main


def load_for_append(out: FilePath, device: str) -> tuple[list[dict], list[dict]]:
    """(rows, earlier runs' provenance) of an existing result; refuses another card's file."""
    if not out.exists():
        return [], []
    old = json.loads(out.read_text())
    legacy = {"device": old.get("device"), "date": old.get("date")}
    rows = [r if "run" in r else {**r, "run": legacy} for r in old.get("rows", [])]
    cards = sorted({r["run"].get("device") for r in rows} | {old.get("device")} - {None})
    if any(card != device for card in cards):
        raise SystemExit(
            f"--append: {out} holds rows measured on {', '.join(map(repr, cards))}; this run is "
            f"on {device!r}. Write to another --out, or drop --append to start the file afresh."
        )
    earlier = old.get("earlier_runs", []) + [
        {k: v for k, v in old.items() if k not in ("rows", "ratios", "earlier_runs")}
    ]
    return rows, earlier


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny shapes for a CPU smoke test")
    ap.add_argument("--batches", default=None, help="problem batches (default 1,64,1024,8192)")
    ap.add_argument("--ks", default=None, help="expansion widths K (default 1,2,3,4,5)")
    ap.add_argument("--models", default="null,transformer")
    ap.add_argument("--impls", default=",".join(IMPLS), help=f"any of {', '.join(IMPLS)}")
    ap.add_argument("--iterations", type=int, default=4, help="M rounds (vinejax)")
    ap.add_argument("--frontier", type=int, default=2, help="B leaves per round (vinejax)")
    ap.add_argument("--repeats", type=int, default=10, help="timed runs per row (>= 10 kept)")
    ap.add_argument("--budget-s", type=float, default=20.0, help="timing seconds per row")
    ap.add_argument("--max-rows", type=int, default=4096, help="rows per transformer call")
    ap.add_argument("--out", default=None, help="default bench/results/search[_quick].json")
    ap.add_argument("--append", action="store_true", help="merge rows into an existing --out")
    ap.add_argument(
        "--checkpoint",
        default=None,
        help="a System 2 training run: the trained "
        "model replaces the random-weight stand-in (needs --data)",
    )
    ap.add_argument("--data", default=None, help="the dataset of --checkpoint (problems)")
    ap.add_argument(
        "--unroll-layers",
        default=None,
        choices=("on", "off"),
        help="with --checkpoint: the model's cached calls run their layers unrolled over "
        "per-layer caches (on) or as a scan over a stacked cache (off); default: the "
        "checkpoint's system2.model.Config.unroll_cached",
    )
    ap.add_argument(
        "--draft-block",
        type=int,
        default=4,
        help="with --checkpoint: predict decodes nodes speculatively with the parent as the "
        "draft, this many tokens a decoding call (1: one token a call)",
    )
    ap.add_argument(
        "--reuse-prefill",
        default="on",
        choices=("on", "off"),
        help="with --checkpoint: predict feeds each child's edge after propose's prefill of "
        "its leaf (on) or prefills the child's whole history itself (off)",
    )
    args = ap.parse_args()
    if (args.checkpoint is None) != (args.data is None):
        ap.error("--checkpoint and --data go together")
    impls = args.impls.split(",")
    if unknown := sorted(set(impls) - set(IMPLS)):
        ap.error(f"unknown impls {unknown}; known: {', '.join(IMPLS)}")

    shapes = QUICK_SHAPES if args.quick else FULL_SHAPES
    if args.quick:
        args.lm = nn.TransformerConfig(shapes.vocab, 32, 1, 2, 1, 64)
    else:
        args.lm = nn.TransformerConfig(shapes.vocab, 128, 2, 4, 1, 512)
    args.dtype = "float32" if jax.default_backend() == "cpu" else "bfloat16"
    default_batches = "1,4" if args.quick else "1,64,1024,8192"
    batches = [int(b) for b in (args.batches or default_batches).split(",")]
    ks = [int(k) for k in (args.ks or ("1,3" if args.quick else "1,2,3,4,5")).split(",")]
    out = FilePath(args.out or f"bench/results/search{'_quick' if args.quick else ''}.json")

    info = run_info("mctx", seeds=SEEDS)
    setup = {
        "iterations": args.iterations,
        "frontier": args.frontier,
        "shapes": dataclasses.asdict(shapes),
        "transformer": io.config_to_json(args.lm)
        if args.checkpoint is None
        else {
            "checkpoint": args.checkpoint,
            "data": args.data,
            "unroll_layers": args.unroll_layers or "the checkpoint's",
            "draft_block": args.draft_block,
            "reuse_prefill": args.reuse_prefill,
        },
        "dtype": args.dtype,
        "max_rows": args.max_rows,
        "repeats": args.repeats,
        "budget_s": args.budget_s,
        "mctx_policy": "gumbel_muzero_policy, num_actions=K, num_simulations=M*B*K, "
        "max_num_considered_actions=K",
    }
    rows, earlier = load_for_append(out, info["device"]) if args.append else ([], [])
    result = {
        **info,
        "setup": setup,
        "comparison": COMPARISON,
        "loops": LOOPS,
        "model_rows_per_search": {
            "vinejax": "propose M*B, predict M*B*K, value 1 + M*B*K",
            "mctx": "propose 1 + S, predict S, value 1 + S (S = M*B*K)",
        },
        "model_flops": "transformer only, per problem and search: vinejax.system2.standin."
        "flops_per_row (matmul FLOPs as executed) times model_rows",
        "chunking": "transformer: the same problems per lax.map step on every impl (the most "
        "whose B*K-row vinejax calls fit max_rows); null: no chunking",
        "earlier_runs": earlier,
        "rows": rows,
    }
    stamp = {
        "device": info["device"],
        "backend": info["backend"],
        "commit": info["git"]["commit"],
        "dirty": info["git"]["dirty"],
    }
    key = lambda r: (r["impl"], r["model"], r["k"], r["batch"])

    print(
        f"device {info['device']} ({info['backend']}), {args.iterations} rounds x "
        f"{args.frontier} leaves"
    )
    print(
        f"{'impl':16} {'model':11} {'K':>2} {'batch':>5} {'rows':>5} {'latency ms':>11} "
        f"{'plans/s':>11} {'compile s':>9}"
    )
    for model in args.models.split(","):
        for k in ks:
            for batch in batches:
                for impl in impls:
                    try:
                        row = bench_row(impl, model, k, batch, args, shapes)
                    except Exception as e:  # e.g. out of memory: record it, go on
                        row = {"impl": impl, "model": model, "k": k, "batch": batch}
                        row["error"] = repr(e)[:500]
                        print(
                            f"{impl:16} {model:11} {k:2d} {batch:5d}  failed: {row['error'][:120]}"
                        )
                    else:
                        print(
                            f"{impl:16} {model:11} {k:2d} {batch:5d} {row['model_rows']['total']:5d} "
                            f"{row['latency_ms']:11.3f} {row['plans_per_s']:11.1f} "
                            f"{row['compile_s']:9.1f}"
                        )
                    row["run"] = {**stamp, "date": _now()}
                    row["setup"] = setup
                    result["rows"] = [r for r in result["rows"] if key(r) != key(row)] + [row]
                    result["ratios"] = ratios(result["rows"])
                    write_result(out, result)  # after every row: a timeout keeps what ran
    _print_ratios(result["ratios"])
    write_result(out, result, complete=True)
    print(f"wrote {out}")


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _print_ratios(ratios: list[dict]):
    if ratios:
        print("\nmctx latency / vinejax latency at equal tree size: raw, per model row, per FLOP")
        for r in ratios:
            flop = "" if r["per_flop"] is None else f" {r['per_flop']:7.2f}x"
            print(
                f"  {r['mctx']:13} / {r['vinejax']:16} {r['model']:11} K={r['k']} "
                f"batch={r['batch']:5d}: {r['latency']:7.2f}x {r['per_row']:7.2f}x{flop}"
            )


if __name__ == "__main__":
    main()
