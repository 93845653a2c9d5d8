#!/usr/bin/env bash
# Sets up the environment (scripts/setup.sh) and runs the demo on a synthetic sequence.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PY=.venv/bin/python
[ "${CARI4D_USE_ACTIVE_ENV:-0}" = "1" ] && [ -n "${VIRTUAL_ENV:-}" ] && PY="$VIRTUAL_ENV/bin/python"
"$(dirname "$PY")/cari4d" demo "$@"
