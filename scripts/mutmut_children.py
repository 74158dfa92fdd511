"""mutmut maps tests to functions from the calls it sees in its own process, and drops the calls a
test makes in a child process: the command line run as a subprocess, the conversion's worker
pool. A mutant of a function reached only there is "no tests" although tests run it, and one
of a function reached in both is run without the tests that reach it in a child, so it can
"survive" them. This runs the sample's (sample.txt) "no tests" and survivors again, each with
MUTANT_UNDER_TEST set (children inherit it; tests/conftest.py points their PYTHONPATH at the
mutated tree) against the test files that drive that code through child processes (the table
below; only files of the selection given; a module in no row gets the whole selection), two at
a time (HODATA_MUTMUT_CHILDREN).

It first prints mutmut's own outcomes for the sample. Run by scripts/mutmut.sh in the mutmut
folder, after `mutmut run`:
    python scripts/mutmut_children.py RESULTS TIMEOUT [TEST FILES AND --OPTIONS]
RESULTS is the output of `mutmut results --all true`. Outcomes are appended to
untracked.txt, and a rerun resumes.
"""

import collections
import concurrent.futures
import os
import subprocess
import sys

results, timeout, selection = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
CHILD_TESTS = {  # module prefix -> test files that run its code in child processes; the longest prefix wins
    "hodata.sources.dexycb": ["test_dexycb_convert", "test_dexycb_minus", "test_dexycb_splits"],
    "hodata.sources.ho3d": ["test_ho3d", "test_ho3d_v3"],
    "hodata.sources.obman": ["test_obman"],
    "hodata.sources.fhb": ["test_fhb"],
    "hodata.sources.oakink": ["test_oakink"],
    "hodata.sources": ["test_source_contract", "test_bad_input"],
    "hodata.protocols.dexycb_hpe": ["test_eval", "test_model_exchange"],  # the latter writes the result file
    "hodata.protocols.ho3d_challenge": ["test_eval"],
    "hodata.protocols.oakink_hmr": ["test_oakink"],
    "hodata.conversion.remote_out": ["test_s3", "test_remote"],
    "hodata.conversion.reencode": ["test_fhb", "test_writer"],
    "hodata.conversion.run": ["test_writer", "test_dexycb_convert", "test_bad_input", "test_s3"],
    "hodata.conversion": ["test_writer", "test_dexycb_convert", "test_bad_input"],
    "hodata.verify": ["test_verify"],
    "hodata.tario": ["test_tario", "test_writer"],
    "hodata.stream": ["test_stream", "test_epochs"],
    "hodata.crops": ["test_stream", "test_loader_options"],
    "hodata.safe_pickle": ["test_hostile_pickles", "test_ho3d", "test_obman"],
}

sample = set(open("sample.txt").read().split())
rows = [line.strip().rsplit(": ", 1) for line in open(results) if ": " in line]
counts = collections.Counter(status for name, status in rows if name in sample)
print(f"[mutmut] outcome per sampled mutant (of {len(rows)}):")
for status, n in counts.most_common():
    print(f"{n:7d} {status}")
print(f"{len(sample) - sum(counts.values()):7d} not reported", flush=True)
untracked = sorted(name for name, status in rows if name in sample and status in ("no tests", "survived"))
deselect = [a for a in selection if a.startswith("--")]
files = [a for a in selection if not a.startswith("--")]
outcomes = collections.Counter()
done = dict(line.strip().rsplit(": ", 1) for line in open("untracked.txt")) if os.path.exists("untracked.txt") else {}


def run_one(name):
    prefixes = [p for p in CHILD_TESTS if name.startswith(p + ".")]
    stems = set(CHILD_TESTS[max(prefixes, key=len)]) if prefixes else set()
    chosen = [f for f in files if os.path.basename(f).removesuffix(".py") in stems] or files
    env = {**os.environ, "MUTANT_UNDER_TEST": name}
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:randomly", "-p", "no:cacheprovider", *chosen, *deselect]
    try:
        rc = subprocess.run(cmd, cwd="mutants", env=env, capture_output=True, timeout=timeout).returncode
        status = {0: "survived", 1: "killed", 5: "no tests"}.get(rc, f"exit {rc}")
    except subprocess.TimeoutExpired:
        status = "timeout"
    return name, status, chosen


for name in untracked:
    if name in done:  # a rerun in the same folder resumes
        outcomes[done[name]] += 1
todo = [name for name in untracked if name not in done]
with concurrent.futures.ThreadPoolExecutor(int(os.environ.get("HODATA_MUTMUT_CHILDREN", "2"))) as pool:
    for name, status, chosen in pool.map(run_one, todo):
        outcomes[status] += 1
        print(f"[mutmut] {name}: {status} ({' '.join(os.path.basename(f) for f in chosen)})", flush=True)
        with open("untracked.txt", "a") as fh:
            fh.write(f"{name}: {status}\n")
print(f"[mutmut] of the sample, the {len(untracked)} mutants mutmut left 'no tests' or 'survived', run against the tests that reach them in child processes:")
for status, n in outcomes.most_common():
    print(f"{n:7d} {status}")
