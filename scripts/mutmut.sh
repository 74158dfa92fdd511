#!/usr/bin/env bash
# The mutation score of the critical modules with mutmut ([tool.mutmut] in pyproject.toml):
#   bash scripts/mutmut.sh                      # every module listed there, against the whole suite
#   bash scripts/mutmut.sh hodata/metrics.py -- tests/test_metrics.py
#   HODATA_MUTMUT_SAMPLE=100 bash scripts/mutmut.sh -- tests/test_a.py ...   # a random sample
# Modules (patterns as in only_mutate) narrow what is mutated; the test files after `--` narrow
# what runs (per mutant mutmut runs only the tests that reached the mutated function). It works
# in a scratch copy of the committed files (.mutmut/, its mutants/ inside), never in the
# checkout, and resumes where it stopped. The whole list takes hours on 2 cores.
#
# HODATA_MUTMUT_SAMPLE=N runs N mutants drawn uniformly (random.Random(HODATA_MUTMUT_SEED, 0))
# from every mutant of the modules, once mutmut has generated them and mapped the tests, and
# prints the outcomes of those N only: an estimate of a long list's score (the names are kept
# in $work/sample.txt; a rerun in the same folder runs the same sample). It then runs the
# sample's "no tests" and survivors again against the tests that reach their code in child
# processes, which mutmut does not see (scripts/mutmut_children.py; per mutant at most
# HODATA_MUTMUT_UNTRACKED_TIMEOUT seconds, default 900).
#
# Timeouts. mutmut forks each mutant's test run from a process that has already run tests, and
# the OpenMP runtime torch uses is not fork-safe: a child whose parent had started OpenMP's
# threads blocks for ever in its first parallel matrix product (seen with py-spy: libgomp, in
# device_crops.warp), and mutmut then classes the mutant a timeout, which it counts as killed.
# So the run uses one OpenMP (and MKL, and OpenCV) thread: no pool, nothing to deadlock.
# mutmut's time limit is (the tests' call time + timeout_constant) x timeout_multiplier (wall;
# twice that in CPU), and the call time leaves out fixture setup, so a test whose fixture
# converts a dataset needs a larger constant: HODATA_MUTMUT_TIMEOUT_CONSTANT (default 1 s) and
# HODATA_MUTMUT_TIMEOUT_MULTIPLIER (default 15).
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
for env, key in (("HODATA_MUTMUT_TIMEOUT_MULTIPLIER", "timeout_multiplier"),
                 ("HODATA_MUTMUT_TIMEOUT_CONSTANT", "timeout_constant")):
    if os.environ.get(env):
        text = text.replace("[tool.mutmut]\n", f"[tool.mutmut]\n{key} = {float(os.environ[env])}\n")
open(path, "w").write(text)
PY
cd "$work"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENCV_FOR_THREADS_NUM=1  # fork-safe: see the top
children="${HODATA_MUTMUT_CHILDREN:-2}"
if [ -z "${HODATA_MUTMUT_SAMPLE:-}" ]; then
  mutmut run --max-children "$children" || true
  echo "[mutmut] outcome per mutant (mutmut results --all true):"
  mutmut results --all true | awk -F': ' '{print $NF}' | sort | uniq -c
  exit 0
fi
if [ ! -s sample.txt ]; then
  # mutmut has no "generate and map only", and it saves its map of tests to functions only when
  # a run ends (a run stopped by a filter that matches nothing leaves the map empty, and every
  # mutant after it "no tests"). So the first pass generates every mutant, maps the tests, and
  # runs the first mutant of each function of the first module listed: a few.
  first=$(python -c 'import tomllib; m = tomllib.load(open("pyproject.toml", "rb"))["tool"]["mutmut"]["only_mutate"][0]
print(m.removesuffix(".py").replace("/", ".").replace("*", "").rstrip("."))')
  mutmut run --max-children "$children" "${first}*__mutmut_1" > generate.log 2>&1 || true
  if ! python -c 'import json, sys; sys.exit(not json.load(open("mutants/mutmut-stats.json"))["tests_by_mangled_function_name"])' 2>/dev/null; then
    echo "[mutmut] mapping the tests to the mutated functions failed; see $work/generate.log" >&2
    tail -n 30 generate.log >&2
    exit 1
  fi
  # every mutant's name from `mutmut results` (not print-time-estimates: its listing of the tests
  # drops them all from the map as "obsolete", and every mutant after it is "no tests")
  mutmut results --all true | sed -n 's/^ *\([^ ]*__mutmut_[0-9]*\): .*/\1/p' | sort > all_mutants.txt
  python - all_mutants.txt "${HODATA_MUTMUT_SAMPLE}" "${HODATA_MUTMUT_SEED:-0}" > sample.txt <<'PY'
import random, sys
names = open(sys.argv[1]).read().split()
print("\n".join(sorted(random.Random(int(sys.argv[3])).sample(names, min(int(sys.argv[2]), len(names))))))
PY
  echo "[mutmut] sampled $(wc -l < sample.txt) of $(wc -l < all_mutants.txt) mutants"
fi
mapfile -t sample < sample.txt
mutmut run --max-children "$children" "${sample[@]}" || true
# mutmut's outcomes for the sample, then its "no tests" and survivors run again against the
# tests that reach them in child processes, whose calls mutmut does not see
mutmut results --all true > results.txt
python scripts/mutmut_children.py results.txt "${HODATA_MUTMUT_UNTRACKED_TIMEOUT:-900}" "${tests[@]}"
