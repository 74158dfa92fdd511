#!/usr/bin/env bash
# Sets up .venv (if needed) and runs the test suite (all extras: the loader, model and report tests need them).
set -euo pipefail
cd "$(dirname "$0")/.."
HODATA_EXTRAS=test,train,report,croissant . scripts/venv.sh
# Two pytest workers, whole files each (module fixtures are built once): on 2 cores the suite's
# single-threaded stretches no longer leave a core idle.
python -m pytest -q -rs -n "${HODATA_TEST_WORKERS:-2}" --dist loadfile "$@"
