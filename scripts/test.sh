#!/usr/bin/env bash
# Set everything up (idempotent), lint, and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/bootstrap.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/ruff check src tests benchmarks experiments
# Test files run in parallel workers (pytest-xdist, one file per worker: module fixtures stay whole);
# MMDS_TEST_WORKERS=1 runs them in this process.
WORKERS=${MMDS_TEST_WORKERS:-$(.venv/bin/python -c 'import os; print(max(1, min(4, len(os.sched_getaffinity(0)))))')}
if [ "$WORKERS" -gt 1 ]; then
  exec .venv/bin/python -m pytest -n "$WORKERS" --dist loadfile "$@"
fi
exec .venv/bin/python -m pytest "$@"
