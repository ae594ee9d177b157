#!/usr/bin/env bash
# Set everything up (idempotent), lint, and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/bootstrap.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/ruff check src tests benchmarks experiments
exec .venv/bin/python -m pytest "$@"
