"""Shared benchmark plumbing: provenance of a result JSON, timing, card peaks.

Every bench writes `{**run_info(...), ...}` and rewrites its JSON as rows arrive with
`complete: false`, then once more with `complete: true` (`write_result`), so a run cut
off by a time cap is recognisable.

Timing (`measure`): one first call (trace, compile, run), one warm-up call, then
`repeats` timed calls (default 10), every sample kept. `compile_s` is the first call
minus the median steady call: tracing + lowering + XLA compilation (+ autotuning), not
the run itself. The same definition everywhere (`COMPILE_S`), for any callable.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

from vinejax import io

REPO = Path(__file__).resolve().parent.parent
DEFAULT_REPEATS = 10
COMPILE_S = "first call minus the median steady call (trace + lower + compile, not the run)"

# Dense (no sparsity) bf16 tensor-core peaks from the datasheets, FLOP/s, matched against
# jax's device_kind in order (the first pattern found in it wins).
SPEC_PEAK_BF16 = (
    ("H200", "H200", 989.4e12),
    ("H100 PCIe", "H100 PCIe", 756e12),
    ("H100 80GB HBM3", "H100 SXM", 989.4e12),
    ("H100 SXM", "H100 SXM", 989.4e12),
)
CUDA_PACKAGES = (
    "jax-cuda12-plugin",
    "jax-cuda12-pjrt",
    "jax-cuda13-plugin",
    "jax-cuda13-pjrt",
    "nvidia-cuda-runtime-cu12",
    "nvidia-cudnn-cu12",
    "nvidia-cuda-runtime",
    "nvidia-cudnn-cu13",
)


def version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def spec_peak_bf16(device_kind: str) -> tuple[float | None, str]:
    """(dense bf16 FLOP/s or None, the card it was read as or why not)."""
    for pattern, card, peak in SPEC_PEAK_BF16:
        if pattern.lower() in device_kind.lower():
            return peak, card
    known = ", ".join(dict.fromkeys(card for _, card, _ in SPEC_PEAK_BF16))
    return None, f"no spec peak for device {device_kind!r}; known: {known}"


# ----------------------------------------------------------------------------- provenance


def run_info(*packages: str, seeds: dict | None = None) -> dict:
    """Provenance of a result JSON: device, versions, commit, environment, command, date.

    packages: extra distributions whose versions to record (e.g. "mctx").
    seeds: the PRNG seeds the bench used, by role.
    """
    return {
        "device": jax.devices()[0].device_kind,
        "device_count": jax.device_count(),
        "backend": jax.default_backend(),
        "versions": {
            "jax": jax.__version__,
            "jaxlib": version("jaxlib"),
            **{p: version(p) for p in CUDA_PACKAGES if version(p)},
            "numpy": np.__version__,
            "python": platform.python_version(),
            **{p: version(p) for p in packages},
        },
        "gpu": _nvidia_smi(),
        "git": _git(),
        "env": {
            k: v for k, v in sorted(os.environ.items()) if k == "XLA_FLAGS" or k.startswith("JAX_")
        },
        "compilation_cache_dir": jax.config.jax_compilation_cache_dir,
        "argv": sys.argv,
        "seeds": seeds or {},
        "timing": {"default_repeats": DEFAULT_REPEATS, "compile_s": COMPILE_S},
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "complete": False,
    }


def write_result(path, result: dict, *, complete: bool = False) -> None:
    """Writes `result` atomically with its `complete` flag (true only for the last write).
    A value that is not a finite number (a metric with no data: nan) is written as null,
    which strict JSON readers accept; Python's `NaN` they do not."""
    io.atomic_write_json(path, _finite({**result, "complete": complete}))


def _finite(tree):
    if isinstance(tree, dict):
        return {k: _finite(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return [_finite(v) for v in tree]
    if isinstance(tree, float) and not np.isfinite(tree):
        return None
    return tree


def _run(*cmd: str, cwd=None) -> str | None:
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=20, cwd=cwd)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def _git() -> dict:
    """Commit and dirty flag of the checkout. $VINEJAX_COMMIT and $VINEJAX_DIRTY ("0" /
    "1"), where the caller sets them, come first: the tree a GPU machine is sent may come
    with no .git, or with one that stood still at an earlier commit (whose `changed` would
    list the commits since as dirt). Without either: null."""
    commit = _run("git", "rev-parse", "HEAD", cwd=REPO)
    if commit is None or os.environ.get("VINEJAX_COMMIT"):
        dirty = {"0": False, "1": True}.get(os.environ.get("VINEJAX_DIRTY", ""))
        return {"commit": os.environ.get("VINEJAX_COMMIT"), "dirty": dirty, "source": "env"}
    status = _run("git", "status", "--porcelain", cwd=REPO) or ""
    changed = [line[3:] for line in status.splitlines()]
    return {"commit": commit.strip(), "dirty": bool(changed), "changed": changed, "source": "git"}


def _nvidia_smi() -> dict | None:
    """Driver, CUDA (driver API) version and cards, from nvidia-smi; None without it."""
    query = _run(
        "nvidia-smi",
        "--query-gpu=name,memory.total,driver_version,clocks.max.sm,power.limit",
        "--format=csv,noheader",
    )
    if query is None:
        return None
    header = _run("nvidia-smi") or ""
    cuda = header.split("CUDA Version:")[1].split()[0] if "CUDA Version:" in header else None
    cards = [line.strip() for line in query.strip().splitlines()]
    return {"cards": cards, "driver": cards[0].split(", ")[2] if cards else None, "cuda": cuda}


# ----------------------------------------------------------------------------- timing


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds of one `measure`: the first call, the warm-up call and every timed call
    (and, with `between`, every timed call of it)."""

    first_call_s: float
    warmup_s: float
    samples_s: tuple[float, ...]
    between_s: tuple[float, ...] = ()

    @property
    def median_s(self) -> float:
        return statistics.median(self.samples_s)

    @property
    def compile_s(self) -> float:
        return max(self.first_call_s - self.median_s, 0.0)

    def to_json(self) -> dict:
        return {
            "median_s": self.median_s,
            "min_s": min(self.samples_s),
            "compile_s": self.compile_s,
            "first_call_s": self.first_call_s,
            "warmup_s": self.warmup_s,
            "runs": len(self.samples_s),
            "samples_s": list(self.samples_s),
        }


def measure(
    fn, *args, repeats: int = DEFAULT_REPEATS, budget_s: float = 60.0, between=None
) -> Timing:
    """Times `fn(*args)` (blocking on its outputs) after a compiling and a warm-up call.

    Runs `repeats` timed calls, fewer where they would take longer than `budget_s`, but
    never fewer than min(repeats, DEFAULT_REPEATS). between: a zero-argument callable
    timed after each of fn's calls (`Timing.between_s`; its first call is its warm-up), so
    that a ratio of the two sees the same machine: on a shared CPU the speed drifts by
    tens of percent over a minute.
    """
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    if between is not None:
        between()
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    warmup = time.perf_counter() - t
    floor = min(repeats, DEFAULT_REPEATS)
    repeats = min(repeats, max(floor, int(budget_s / max(warmup, 1e-9))))
    samples, between_s = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        samples.append(time.perf_counter() - t)
        if between is not None:
            t = time.perf_counter()
            between()
            between_s.append(time.perf_counter() - t)
    return Timing(first, warmup, tuple(samples), tuple(between_s))


def median_latency(fn, *args, repeats: int, budget_s: float) -> tuple[float, float, int]:
    """(compile s, median s, timed runs) of `measure`; `measure` keeps every sample."""
    timing = measure(fn, *args, repeats=repeats, budget_s=budget_s)
    return timing.compile_s, timing.median_s, len(timing.samples_s)


def peak_memory_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")
