"""Per-path statistics of a demonstration set: a table and a tree figure.

A path is a way to do the task (`collect.task_paths`), named by its steps:
"3s/small>round>rectangular" (strip, then the charger order) or "box/push" (distractor,
then strategy). The tree has one node per path prefix, with the trials that went
through it, their successes and p = successes / trials, as the paper's data-statistics
figures show where the demonstrations branch and which branches work.
"""

from __future__ import annotations

import re
from pathlib import Path as _Path

import numpy as np


def steps(path: str) -> tuple[str, ...]:
    return tuple(s for s in re.split(r"[/>]", path) if s)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (95% by default); (nan, nan) for n = 0."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(centre - half, 0.0)), float(min(centre + half, 1.0))


def path_rows(paths, path_ids, success, cause=None, cause_names=()) -> list[dict]:
    """One row per path: path, n (trials), successes, success_rate (nan for no trials), its
    Wilson interval ci_low / ci_high and, given each episode's cause (index into
    cause_names, -1 none), causes: failures per cause."""
    path_ids, success = np.asarray(path_ids), np.asarray(success, bool)
    rows = []
    for i, name in enumerate(paths):
        hit = path_ids == i
        n, s = int(hit.sum()), int(success[hit].sum())
        lo, hi = wilson(s, n)
        row = {
            "path": name,
            "n": n,
            "successes": s,
            "success_rate": s / n if n else float("nan"),
            "ci_low": lo,
            "ci_high": hi,
        }
        if cause is not None:
            c = np.asarray(cause)[hit & ~success]
            row["causes"] = {
                k: int((c == j).sum()) for j, k in enumerate(cause_names) if (c == j).any()
            }
        rows.append(row)
    return rows


def tree(rows: list[dict]) -> dict:
    """{prefix tuple: (trials, successes)} over every prefix of every path (root: ())."""
    out: dict[tuple, list[int]] = {}
    for r in rows:
        parts = steps(r["path"])
        for d in range(len(parts) + 1):
            acc = out.setdefault(parts[:d], [0, 0])
            acc[0] += r["n"]
            acc[1] += r["successes"]
    return {k: tuple(v) for k, v in out.items()}


def format_table(rows: list[dict], title: str = "") -> str:
    width = max([len(r["path"]) for r in rows] + [4])
    lines = [title] if title else []
    lines.append(f"{'path':{width}} {'trials':>6} {'successes':>9} {'p':>5}  {'95% CI':11}  causes")
    for r in rows:
        ci = f"{r['ci_low']:.2f}-{r['ci_high']:.2f}" if "ci_low" in r else ""
        causes = ", ".join(f"{k} {v}" for k, v in r.get("causes", {}).items())
        lines.append(
            f"{r['path']:{width}} {r['n']:6d} {r['successes']:9d} {r['success_rate']:5.2f}  "
            f"{ci:11}  {causes}"
        )
    n, s = sum(r["n"] for r in rows), sum(r["successes"] for r in rows)
    lines.append(f"{'all':{width}} {n:6d} {s:9d} {s / max(n, 1):5.2f}")
    return "\n".join(lines)


def plot_tree(rows: list[dict], png, title: str = "") -> None:
    """Draws the path tree (left to right, coloured by p) to a PNG file (needs matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise ImportError("plot_tree needs matplotlib: pip install 'vinejax[notebooks]'") from e
    stats = tree(rows)
    leaves = sorted(
        k for k in stats if not any(len(o) > len(k) and o[: len(k)] == k for o in stats)
    )
    y = {leaf: float(i) for i, leaf in enumerate(leaves)}
    for prefix in sorted(stats, key=len, reverse=True):
        if prefix not in y:
            kids = [y[k] for k in stats if len(k) == len(prefix) + 1 and k[: len(prefix)] == prefix]
            y[prefix] = float(np.mean(kids))
    depth = max(len(k) for k in stats)
    fig, ax = plt.subplots(figsize=(2.4 * (depth + 1), 0.45 * len(leaves) + 1.2))
    cmap = plt.get_cmap("RdYlGn")
    for prefix, (n, s) in stats.items():
        if prefix:
            parent = prefix[:-1]
            ax.plot([len(parent), len(prefix)], [y[parent], y[prefix]], color="0.6", lw=1, zorder=1)
        p = s / n if n else 0.0
        label = (prefix[-1] if prefix else "start") + f"\n{s}/{n}  p={p:.2f}"
        ax.text(
            len(prefix),
            y[prefix],
            label,
            ha="center",
            va="center",
            fontsize=7,
            zorder=2,
            bbox=dict(boxstyle="round,pad=0.3", fc=cmap(p), ec="0.3", lw=0.5),
        )
    ax.set_xlim(-0.6, depth + 0.6)
    ax.set_ylim(-0.8, len(leaves) - 0.2)
    ax.invert_yaxis()
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _Path(png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=150)
    plt.close(fig)


def dataset_rows(ds) -> list[dict]:
    """path_rows of a loaded dataset (`datasets.load`), path names from its manifest."""
    from vinejax.envs import base

    ep = ds.episodes
    names = base.failure_causes(ds.task)
    return path_rows(ds.manifest["info"]["paths"], ep.path_id, ep.success, ep.cause, names)


def summary(ds, timing: dict | None = None) -> str:
    """The per-path table, segmentation check and sizes of a dataset (what collection prints)."""
    ep = ds.episodes
    ok = ep.success
    recovered = float(ep.plan_recovered[ok].mean()) if ok.any() else float("nan")
    lines = [
        format_table(dataset_rows(ds), f"{ds.manifest['task']}: per-path success ({ds.root})"),
        f"segmentation recovers the commanded edges in {recovered:.3f} of successful episodes",
        f"{len(ds)} episodes, {len(ds.frames.obs)} frames, "
        f"{int(ep.n_tuples.sum())} D_sys2 tuples, {int((ds.frames.segment >= 0).sum())} "
        "segment frames",
    ]
    if timing:
        lines.append(
            f"{timing['episodes_per_s']:.1f} episodes/s after the first batch "
            f"({timing['first_batch_s']:.0f} s with compile); batch {timing['batch_size']} = "
            f"{timing['devices']} device(s) x {timing['per_device']}"
        )
    return "\n".join(lines)


def dataset_row(ds, timing: dict, scale: str) -> dict:
    """One `families[]` row of bench/results/datasets.json for a collected dataset."""
    ep = ds.episodes
    ok = ep.success
    return {
        "family": ds.manifest["task"],
        "scale": scale,
        "episodes": len(ds),
        "frames": int(len(ds.frames.obs)),
        "sys2_tuples": int(ep.n_tuples.sum()),
        "success_rate": float(ok.mean()),
        "segmentation_recovered": float(ep.plan_recovered[ok].mean()) if ok.any() else None,
        "paths": [
            {k: r[k] for k in ("path", "n", "successes", "success_rate", "ci_low", "ci_high")}
            | {"causes": r.get("causes", {})}
            for r in dataset_rows(ds)
        ],
        "episodes_per_s": timing["episodes_per_s"],
        "batch_size": timing["batch_size"],
        "first_batch_s": timing["first_batch_s"],
        "wall_s": timing["wall_s"],
    }
