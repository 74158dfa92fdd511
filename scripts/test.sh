#!/usr/bin/env bash
# Sets up .venv (if needed) and runs the test suite (all extras: the loader, model and report tests need them).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch is pinned to the local CPU build (an unpinned torch would pull a multi-GB CUDA build).
python -m pip install -q torch==2.13.0
python -m pip install -q -e '.[test,train,report,croissant]'
python -m pytest -q -rs "$@"
