"""DFS preorder keys on this device: exact or not, by how they are computed.

`search.dfs_search` orders its leaves by float32 base-(J + 1) keys of their edge ranks,
exact below 2^24. This times nothing: for every node of complete J-ary trees of depth D
(the deepest dfs_config allows for J) it computes the keys as a float32 matmul (before
f392d72) and as the sum of exact products (`search._preorder_keys` now), and counts keys
that differ from exact int64 ones and breaks in their preorder. On a GPU the matmul runs
at JAX's default precision (TF32 on recent NVIDIA cards). Writes
bench/results/dfs_keys.json.

    python bench/dfs_keys.py
"""

from __future__ import annotations

import argparse
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from common import run_info, write_result

SHAPES = ((2, 15), (4, 10), (8, 7), (2, 8))  # (J, D)


def complete_tree_digits(j: int, d: int) -> np.ndarray:
    """float32[nodes, d]: each node's ranks + 1 along its path, 0 past its depth."""
    nodes = [()]
    for depth in range(1, d + 1):
        nodes += itertools.product(range(1, j + 1), repeat=depth)
    digits = np.zeros((len(nodes), d), np.float32)
    for i, path in enumerate(nodes):
        digits[i, : len(path)] = path
    return digits


def row(j: int, d: int) -> dict:
    base = j + 1
    digits = complete_tree_digits(j, d)
    exact = (digits.astype(np.int64) * base ** np.arange(d - 1, -1, -1, dtype=np.int64)).sum(-1)
    weights = float(base) ** jnp.arange(d - 1, -1, -1, dtype=jnp.float32)
    ways = {
        "matmul": jax.jit(lambda x: x @ weights),
        "sum_of_products": jax.jit(lambda x: jnp.sum(x * weights, -1)),
    }
    order = np.argsort(exact, kind="stable")
    out = {"J": j, "D": d, "nodes": len(digits), "max_key": int(exact.max())}
    for name, fn in ways.items():
        keys = np.asarray(fn(jnp.asarray(digits))).astype(np.int64)
        out[f"{name}_wrong_keys"] = int((keys != exact).sum())
        out[f"{name}_order_breaks"] = int((np.diff(keys[order]) <= 0).sum())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="bench/results/dfs_keys.json")
    args = ap.parse_args()
    result = {
        **run_info(),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
        "rows": [],
    }
    print(f"{'J':>3} {'D':>3} {'nodes':>9} {'matmul wrong':>13} {'breaks':>7} {'sums wrong':>11}")
    for j, d in SHAPES:
        r = row(j, d)
        result["rows"].append(r)
        print(
            f"{j:3d} {d:3d} {r['nodes']:9d} {r['matmul_wrong_keys']:13d} "
            f"{r['matmul_order_breaks']:7d} {r['sum_of_products_wrong_keys']:11d}",
            flush=True,
        )
        write_result(args.out, result)
    write_result(args.out, result, complete=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
