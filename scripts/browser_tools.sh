#!/usr/bin/env bash
# Tools of the checks that open our outputs in the applications people use
# (tests/viz/test_report.py, test_glb.py, test_glb_apps.py): headless Chromium from Debian's
# packages, and the Khronos glTF validator and three.js from npm into .tools/npm.
# A tool that cannot be installed here is named in a warning and its checks skip; nothing fails.
# CARI4D_BROWSER_TOOLS=0 skips this script.
set -uo pipefail
cd "$(dirname "$0")/.."
[ "${CARI4D_BROWSER_TOOLS:-1}" = "0" ] && exit 0

warn() { echo "warning: $1; the checks that need it will skip" >&2; }

if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing chromium (Debian package) for the browser checks"
    export DEBIAN_FRONTEND=noninteractive
    # The package lists of a fresh machine may be stale: update them only when the first try fails.
    apt-get install -y -qq chromium >/dev/null 2>&1 \
      || { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq chromium >/dev/null 2>&1; } \
      || warn "apt-get could not install chromium"
  else
    warn "chromium is not installed (as root: apt-get install chromium)"
  fi
fi

NPM_DIR=.tools/npm
if command -v npm >/dev/null 2>&1; then
  if [ ! -d "$NPM_DIR/node_modules/gltf-validator" ] || [ ! -d "$NPM_DIR/node_modules/three" ]; then
    npm install --prefix "$NPM_DIR" --no-audit --no-fund --silent gltf-validator@2.0.0-dev.3.10 three@0.187.0 \
      >/dev/null 2>&1 || warn "npm could not install gltf-validator and three into $NPM_DIR"
  fi
else
  warn "node and npm are not installed (apt-get install nodejs npm)"
fi
exit 0
