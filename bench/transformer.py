"""Training-step throughput and MFU of vinejax transformers in bf16.

mfu: model FLOP/s over the card's datasheet dense bf16 peak (`common.SPEC_PEAK_BF16`;
null, with a note, for a card the table does not know). mfu_measured_peak: over the
bf16 matmul rate measured in the same run, a chain of dependent [n, n] x [n, n]
products in one jitted call (x <- x @ w, so no product can overlap another or be
dropped), timed after warm-up. Model FLOPs per token follow PaLM (Chowdhery et al.,
2022, App. B): 6 N (N = matmul parameters, LM head included, embedding lookup not)
plus 12 L T d for attention scores and values (full, not causally halved).
The goal is mfu >= 0.40 for the medium model (`MFU_GOAL`).

    python bench/transformer.py            # small + medium on the default device
    python bench/transformer.py --quick    # tiny shapes, a CPU smoke test
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
from common import measure, run_info, spec_peak_bf16, write_result

from vinejax import io, nn, optim

VOCAB = 512  # the closed System 2 vocabulary is a few hundred tokens
MFU_GOAL = 0.40
SEEDS = {"params": 0, "tokens": 1, "matmul": 2}


def matmul_rate(n: int, chain: int) -> dict:
    """Measured bf16 FLOP/s of `chain` dependent [n, n] x [n, n] products (one jitted call).

    w ~ N(0, 1/n) preserves the expected row norm of x, so the chain stays finite without a
    normalising pass (which would add O(n^2) memory traffic to each O(n^3) product).
    """
    kx, kw = jax.random.split(jax.random.key(SEEDS["matmul"]))
    x = jax.random.normal(kx, (n, n), jnp.bfloat16)
    w = (jax.random.normal(kw, (n, n), jnp.float32) / n**0.5).astype(jnp.bfloat16)
    f = jax.jit(lambda x, w: jax.lax.fori_loop(0, chain, lambda _, x: x @ w, x))
    timing = measure(f, x, w)
    return {
        "n": n,
        "chain": chain,
        "flop_per_s": chain * 2 * n**3 / timing.median_s,
        "finite": bool(jnp.isfinite(f(x, w)).all()),
        "timing": timing.to_json(),
    }


def model_flops_per_token(cfg: nn.TransformerConfig, seq: int) -> float:
    d, f, L = cfg.d_model, cfg.d_ff, cfg.n_layers
    kv = cfg.n_kv_heads * cfg.head_dim
    per_layer = d * d * 2 + d * kv * 2 + 3 * d * f  # q, o, k, v, gate/up/down
    n_matmul = L * per_layer + d * cfg.vocab_size
    return 6 * n_matmul + 12 * L * seq * d


def make_train_step(cfg: nn.TransformerConfig, adam: optim.AdamWConfig):
    def loss_fn(params, tokens):
        compute = optim.cast_floating(params, jnp.bfloat16)
        hidden, _ = nn.apply_transformer(
            compute, cfg, tokens[:, :-1], dtype=jnp.bfloat16, is_causal=True
        )
        logits = nn.lm_logits(compute, cfg, hidden)
        logp = jax.nn.log_softmax(logits)
        return -jnp.mean(jnp.take_along_axis(logp, tokens[:, 1:, None], -1))

    def step(params, state, tokens):
        loss, grads = jax.value_and_grad(loss_fn)(params, tokens)
        params, state, _ = optim.adamw_update(params, grads, state, 1e-4, adam)
        return params, state, loss

    return jax.jit(step, donate_argnums=(0, 1))


def bench_model(name: str, cfg: nn.TransformerConfig, seq: int, batch: int, peaks: dict) -> dict:
    """One training step (loss, grads, AdamW) timed; peaks: {"spec", "measured"} FLOP/s."""
    params = jax.jit(nn.init_transformer, static_argnums=1)(jax.random.key(SEEDS["params"]), cfg)
    state = optim.init_adamw(params)
    tokens = jax.random.randint(
        jax.random.key(SEEDS["tokens"]), (batch, seq + 1), 0, cfg.vocab_size
    )
    step = make_train_step(cfg, optim.AdamWConfig())
    carry = [params, state, None]  # params and state are donated: each step feeds the next

    def run(tokens):
        carry[0], carry[1], carry[2] = step(carry[0], carry[1], tokens)
        return carry[2]

    timing = measure(run, tokens)
    dt = timing.median_s
    tokens_per_s = batch * seq / dt
    flops = model_flops_per_token(cfg, seq) * tokens_per_s
    mfu = None if peaks["spec"] is None else flops / peaks["spec"]
    return {
        "name": name,
        "config": io.config_to_json(cfg),
        "batch": batch,
        "seq": seq,
        "step_ms": 1e3 * dt,
        "compile_s": timing.compile_s,
        "tokens_per_s": tokens_per_s,
        "model_tflops_per_s": flops / 1e12,
        "mfu": mfu,
        "mfu_measured_peak": flops / peaks["measured"],
        "mfu_goal_met": None if mfu is None else mfu >= MFU_GOAL,
        "loss": float(carry[2]),
        "timing": timing.to_json(),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny shapes for a CPU smoke test")
    ap.add_argument("--out", default=None, help="default bench/results/transformer[_quick].json")
    ap.add_argument("--batches", default="16,32,64", help="medium-model batches to try")
    args = ap.parse_args()
    args.out = args.out or f"bench/results/transformer{'_quick' if args.quick else ''}.json"

    on_gpu = jax.default_backend() == "gpu"
    impl = "cudnn" if on_gpu else "xla"
    small = nn.TransformerConfig(VOCAB, 256, 4, 4, 4, 704, attention_impl=impl)
    medium = nn.TransformerConfig(VOCAB, 768, 12, 12, 12, 2048, attention_impl=impl)
    if args.quick:
        seq, batches, n, chain = 64, [2], 512, 4
        medium = dataclasses.replace(medium, n_layers=2)
    else:
        seq, batches, n, chain = 512, [int(b) for b in args.batches.split(",")], 8192, 16
    device = jax.devices()[0].device_kind
    spec, card = spec_peak_bf16(device)
    rate = matmul_rate(n, chain)
    peaks = {"spec": spec, "measured": rate["flop_per_s"]}
    print(
        f"device {device}: measured bf16 matmul chain {rate['flop_per_s'] / 1e12:.1f} TFLOP/s; "
        + (f"spec {spec / 1e12:.1f} TFLOP/s ({card})" if spec else card)
    )
    result = {
        **run_info(seeds=SEEDS),
        "spec_bf16_tflops_per_s": None if spec is None else spec / 1e12,
        "spec_card": card if spec else None,
        "mfu_note": "mfu: model FLOP/s / spec dense bf16 peak" if spec else card,
        "matmul_bf16_tflops_per_s": rate["flop_per_s"] / 1e12,
        "matmul": rate,
        "attention": impl,
        "flops_convention": "PaLM App. B: 6N + 12LTd per token",
        "mfu_goal": MFU_GOAL,
        "mfu_goal_met": None,
        "models": [],
    }

    rows = result["models"]
    rows.append(bench_model("small", small, seq, max(batches) * 2, peaks))
    write_result(args.out, result)
    trials = []
    for b in batches:
        trials.append(bench_model("medium", medium, seq, b, peaks))
        write_result(args.out, {**result, "medium_trials": trials})
    best = max(trials, key=lambda r: r["tokens_per_s"])
    sweep = ("batch", "tokens_per_s", "mfu", "mfu_measured_peak", "compile_s")
    rows.append({**best, "batch_sweep": [{k: t[k] for k in sweep} for t in trials]})
    result["mfu_goal_met"] = best["mfu_goal_met"]

    print(
        f"{'model':8} {'batch':>5} {'seq':>4} {'step ms':>8} {'tokens/s':>11} {'TFLOP/s':>8} "
        f"{'MFU':>6} {'of meas.':>8}"
    )
    for r in rows:
        mfu = "  null" if r["mfu"] is None else f"{r['mfu']:6.3f}"
        print(
            f"{r['name']:8} {r['batch']:5d} {r['seq']:4d} {r['step_ms']:8.2f} "
            f"{r['tokens_per_s']:11.0f} {r['model_tflops_per_s']:8.1f} {mfu} "
            f"{r['mfu_measured_peak']:8.3f}"
        )
    print(f"MFU goal {MFU_GOAL}: {'met' if best['mfu_goal_met'] else 'not met'} ({best['mfu']})")
    write_result(args.out, result, complete=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
