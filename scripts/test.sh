#!/usr/bin/env bash
# Sets up .venv (if needed) and runs the test suite (all extras: the loader, model and report tests need them).
set -euo pipefail
cd "$(dirname "$0")/.."
HODATA_EXTRAS=test,train,report,croissant . scripts/venv.sh
# Two pytest workers, whole files each (module fixtures are built once): on 2 cores the suite's
# single-threaded stretches no longer leave a core idle. --no-loadscope-reorder keeps the order
# tests/conftest.py gives (the longest files first); xdist's own order, files with the most tests
# first, started the two-test learnability file last, with the other core idle while it ran.
python -m pytest -q -rs -n "${HODATA_TEST_WORKERS:-2}" --dist loadfile --no-loadscope-reorder "$@"
