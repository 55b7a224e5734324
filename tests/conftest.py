"""Test-wide setup: one CPU core for XLA (MJX deadlock guard), the persistent
compilation cache and XLA:CPU settings that compile fast (`runtime.QUICK_COMPILE_FLAGS`:
most of a cold run is compiling; MJX programs take `runtime.MJX_COMPILER_OPTIONS`),
via vinejax.runtime (set VINEJAX_PIN=0 to opt out of pinning); full-precision matmuls on
an accelerator; the order in which pytest-xdist hands out the test files."""

import jax

from vinejax import runtime

runtime.configure(quick_compile=True)

if jax.default_backend() != "cpu":
    # the tests hold results to numpy and float64 references; a GPU's default matmul
    # precision (TF32) is a speed setting, 1e-3 off them
    jax.config.update("jax_default_matmul_precision", "highest")

# The longest files first (cold compile cache, this 2-core machine, 2026-12-17: seconds
# per file), so that the short ones even out the workers' ends. pytest-xdist hands out
# whole files in collection order (--dist loadfile --no-loadscope-reorder); its default
# order, most tests first, left the MJX files, which have few tests, for last.
LONGEST_FIRST = (
    "test_engines_drawer.py",  # 318
    "test_envs.py",  # 201
    "test_engines_plug.py",  # 201
    "test_parallel.py",  # 191
    "test_cli.py",  # 156
    "test_failures.py",  # 151
    "test_system2.py",  # 150
    "test_data.py",  # 113
    "test_nn.py",  # 104
    "test_search.py",  # 82
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole
