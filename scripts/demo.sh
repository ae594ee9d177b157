#!/usr/bin/env bash
# Set everything up (idempotent) and run the built-in demo. Extra arguments go to `mmds demo`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/bootstrap.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/mmds demo "$@"
