#!/usr/bin/env bash
# The mutation score of the critical modules with mutmut ([tool.mutmut] in pyproject.toml):
#   bash scripts/mutmut.sh                      # every module listed there, against the whole suite
#   bash scripts/mutmut.sh hodata/metrics.py -- tests/test_metrics.py
# HODATA_MUTMUT_TIMEOUT_MULTIPLIER=N sets mutmut's timeout_multiplier (default 15; a mutant's CPU
# limit is (its tests' time + 1 s) x N x 2). mutmut counts a timeout as killed; on crops.py it
# classed as timeouts mutants whose tests pass alone in 3 s (docs/reliability.md), so read
# timeouts before counting them, and raise N rather than lower it.
# Modules (patterns as in only_mutate) narrow what is mutated; the test files after `--` narrow
# what runs (per mutant mutmut runs only the tests that reached the mutated function). It works
# in a scratch copy of the committed files (.mutmut/, its mutants/ inside), never in the
# checkout, and resumes where it stopped. The whole list takes hours on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
HODATA_EXTRAS=test,train,report,mutation . scripts/venv.sh
work="${HODATA_MUTMUT_DIR:-.mutmut}"
mkdir -p "$work"
git ls-files -z | tar --null -T - -cf - | tar -xf - -C "$work"
cp hodata/_jpegregion*.so "$work/hodata/" 2>/dev/null || true  # the built region decoder, if any
modules=(); tests=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do modules+=("$1"); shift; done
if [ "${1:-}" = "--" ]; then shift; tests=("$@"); fi
python - "$work/pyproject.toml" "${#modules[@]}" "${modules[@]}" "${tests[@]}" <<'PY'
import json, os, re, sys
path, n = sys.argv[1], int(sys.argv[2])
modules, tests = sys.argv[3:3 + n], sys.argv[3 + n:]
text = open(path).read()
if modules:
    text = re.sub(r"only_mutate = \[[^\]]*\]", "only_mutate = " + json.dumps(modules), text)
if tests:
    text = text.replace("[tool.mutmut]\n", "[tool.mutmut]\npytest_add_cli_args_test_selection = " + json.dumps(tests) + "\n")
multiplier = os.environ.get("HODATA_MUTMUT_TIMEOUT_MULTIPLIER")
if multiplier:  # a mutant's CPU limit is (test time + 1 s) x this x 2; a timeout counts as killed
    text = text.replace("[tool.mutmut]\n", f"[tool.mutmut]\ntimeout_multiplier = {float(multiplier)}\n")
open(path, "w").write(text)
PY
cd "$work"
mutmut run --max-children "${HODATA_MUTMUT_CHILDREN:-2}" || true
echo "[mutmut] outcome per mutant (mutmut results --all true):"
mutmut results --all true | awk -F': ' '{print $NF}' | sort | uniq -c
