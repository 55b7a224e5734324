#!/usr/bin/env bash
# Runs test files on a GPU machine (JAX with CUDA, no PyPI): the CPU-designed suite on the
# accelerator, under tests/conftest.py's full-precision matmuls. Each FILE[:SECONDS] runs
# alone under its cap (default 150 s); its pytest output goes to $OUT/FILE.txt and one
# summary line per file to stdout.
#   bench/gpu_tests.sh test_search test_nn:120 test_system2:300
# Wheels the machine lacks sit in .whl/ (mujoco, mujoco-mjx, mctx, ...) and .whl/test/
# (pytest, pluggy, iniconfig, packaging, hypothesis, sortedcontainers, attrs,
# pytest-timeout: `pip download --only-binary=:all: --no-deps --python-version 3.12
# --platform manylinux2014_x86_64 --platform any -d .whl/test ...`).
set -u
cd "$(dirname "$0")/.."
out="${OUT:-/tmp/gpu_tests}"
mkdir -p "$out"
python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl .whl/test/*.whl \
  2>&1 | grep -v WARNING
export PYTHONPATH="/tmp/site:$PWD:$PWD/tests" PYTHONUNBUFFERED=1
for spec in "$@"; do
  f=${spec%%:*}
  t=150
  [ "$spec" != "$f" ] && t=${spec##*:}
  timeout "$t" python3 -m pytest -q -p no:cacheprovider --timeout 600 -o addopts="" \
    -m "not slow and not gpu" "tests/$f.py" -rfE >"$out/$f.txt" 2>&1
  echo "$f rc=$? $(tail -n 1 "$out/$f.txt")"
done
