#!/usr/bin/env bash
# Sets up the environment (scripts/setup.sh) and the browser checks' tools (scripts/browser_tools.sh),
# then runs the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/browser_tools.sh
PY=.venv/bin/python
[ "${CARI4D_USE_ACTIVE_ENV:-0}" = "1" ] && [ -n "${VIRTUAL_ENV:-}" ] && PY="$VIRTUAL_ENV/bin/python"
"$PY" -m pytest tests "$@"
