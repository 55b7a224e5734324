"""Process setup for command-line entry points and tests (call before JAX starts).

On a CPU-only machine, XLA's vmapped MJX step loops can deadlock with two CPU
threads (seen on 2-core machines), so MJX work is pinned to one core. The
persistent compilation cache makes the second run of any entry point fast.
mujoco.mjx prints "Failed to import warp" (twice) at import when its optional Warp
backend is absent; vinejax never uses it, so `configure` imports mjx with just those
lines held back.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys

_MJX_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")

# XLA:CPU settings for programs that are compiled far more often than they run (tests).
# LLVM at O0, measured with jaxlib 0.10.2 on a 2-core machine and a cold compile cache:
# tests/test_nn.py and test_search.py in 103 s against 133 s at XLA's default (O3); the C
# engine's 3-episode drawer rollout compiles in 7.5 s against 10.0 s and runs in 0.8 s
# against 0.7 s. MJX's physics runs many times slower at O0 (the same rollout under MJX,
# compiled and run for 20 control steps, had not finished after 4 minutes, against 107 s
# and 4 s at O3), so in such a process MJX programs compile at XLA's own level
# (MJX_COMPILER_OPTIONS). Faster settings were rejected: the MLIR fusion
# emitters off as well (59 s) makes two programs round one observation differently, which
# a stored episode's bit-exact replay catches; the emitters off at O1 or O3 compiles some
# transformer programs for minutes.
QUICK_COMPILE_FLAGS = ("--xla_backend_optimization_level=0",)
MJX_COMPILER_OPTIONS = {"xla_backend_optimization_level": 3}  # XLA's default


def _has_gpu() -> bool:
    return os.path.exists("/dev/nvidia0") or os.environ.get("JAX_PLATFORMS", "") not in ("", "cpu")


def configure(
    pin_cpu: bool | None = None, cache_dir: str | None = None, quick_compile: bool = False
) -> None:
    """Pins to one core on CPU-only machines (VINEJAX_PIN=0 disables) and enables the cache.

    Under `pytest -n N` each worker pins to its own core, so test files run in parallel
    without any process using two XLA threads. Entry points that step no physics
    (training, inspection, System 2's evaluation without level 2) pass pin_cpu=False and keep every core.

    quick_compile: adds QUICK_COMPILE_FLAGS to XLA_FLAGS (this process and its children)
    where XLA_FLAGS does not set those flags already."""
    if pin_cpu is None:
        pin_cpu = os.environ.get("VINEJAX_PIN", "1") != "0" and not _has_gpu()
    if pin_cpu and hasattr(os, "sched_setaffinity"):
        # one core per process; pytest-xdist workers (gw0, gw1, ...) take different cores of
        # the set the first configured process had (children inherit its pinning)
        allowed = os.environ.setdefault(
            "VINEJAX_CPUS", ",".join(map(str, sorted(os.sched_getaffinity(0))))
        )
        cores = [int(c) for c in allowed.split(",")]
        worker = os.environ.get("PYTEST_XDIST_WORKER", "")
        index = int(worker[2:]) if worker[2:].isdigit() else 0
        os.sched_setaffinity(0, {cores[index % len(cores)]})
    if quick_compile:
        os.environ["XLA_FLAGS"] = with_xla_flags(
            os.environ.get("XLA_FLAGS", ""), QUICK_COMPILE_FLAGS
        )
    import jax  # after pinning: XLA sizes its thread pool from the affinity mask

    cache = cache_dir or os.environ.get(
        "VINEJAX_JAX_CACHE", os.path.expanduser("~/.cache/vinejax/jax")
    )
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    quiet_mjx_import()


def with_xla_flags(xla_flags: str, defaults) -> str:
    """XLA_FLAGS `xla_flags` with each of `defaults` ("--name=value") it does not set."""
    flags = xla_flags.split()
    given = {f.split("=")[0] for f in flags}
    return " ".join(flags + [f for f in defaults if f.split("=")[0] not in given])


def quiet_mjx_import() -> None:
    """Imports mujoco.mjx without its warp-backend notices (other output passes through)."""
    if "mujoco.mjx" in sys.modules:
        return
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            import mujoco.mjx  # noqa: F401
    finally:
        for line in printed.getvalue().splitlines():
            if not line.startswith(_MJX_NOISE):
                print(line)
