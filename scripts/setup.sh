#!/usr/bin/env bash
# Creates ./.venv (or uses the active virtual environment) and installs cari4d with every extra.
# Safe to rerun: finished steps are skipped. Usage: source-free, `bash scripts/setup.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ -n "${VIRTUAL_ENV:-}" ] && [ "${CARI4D_USE_ACTIVE_ENV:-0}" = "1" ]; then
  PY="$VIRTUAL_ENV/bin/python"
else
  if [ ! -x .venv/bin/python ]; then
    "${PYTHON:-python3}" -m venv .venv
  fi
  PY=.venv/bin/python
fi
"$PY" -m pip install -q --upgrade pip

# A plain `torch` requirement pulls a multi-GB CUDA build; keep a torch that is already there
# (a user's CUDA build) and otherwise install the CPU build.
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q "torch==${CARI4D_TORCH_VERSION:-2.13.0}"
fi
"$PY" -m pip install -q -e ".[all]"

# anny builds its model cache (~1 minute) on first use; do it once here, not inside a test.
"$PY" - <<'PYEOF'
import os, time
t = time.time()
os.environ.setdefault("WARP_QUIET", "1")
import warp
warp.config.quiet = True
import anny
anny.Anny()
print(f"anny model ready ({time.time() - t:.1f} s)")
PYEOF
echo "environment ready: $PY"
