#!/usr/bin/env bash
# Sets up .venv (if needed) and runs the demo: generate sample DexYCB data, convert, verify, summarise.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
python -m pip install -q -e '.[report]'
hodata demo --out demo_out "$@"
