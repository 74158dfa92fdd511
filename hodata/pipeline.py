"""``hodata pipeline run FILE.yaml``: declarative recipes that chain the stages — generate or
convert → verify → stats → pretrain → fine-tune → evaluate.

A recipe is data::

    name: dexycb-minus
    paths: {DEXYCB: /data/DexYCB, OUT: out}              # path variables (below)
    vars: {WORKERS: "8"}                                 # other variables, substituted as written
    stages:
      - name: convert dexycb minus-train
        hodata: [convert, --dataset, dexycb, --root, "${DEXYCB}", --split, minus-train, --out, "${OUT}/dexycb-minus-train"]
        done_when: ["${OUT}/dexycb-minus-train/manifest.json"]
      - name: pretrain on ObMan
        python: [-m, hodata.model.train, --config, pipelines/train_obman.yaml, --set, "out=${OUT}/runs/obman"]
        done_when: ["${OUT}/runs/obman/final.pt"]

A stage runs ``hodata ARGS`` or ``python ARGS`` in a subprocess; it is skipped when every path of
``done_when`` exists (a conversion's manifest is written last, a run's ``final.pt`` at its end),
and a stage without ``done_when`` always runs (verify). The first failing stage stops the run
with its exit code.

**Where relative paths point.** Everything in a recipe is relative to the recipe's own folder:
its stages run there, and ``done_when`` is read there, so a recipe means the same from any
folder. A variable under ``paths`` is made absolute before it is substituted: its default
against the recipe's folder, a value given with ``--set VAR=VALUE`` or the environment against
the folder you run from (what you type is relative to where you are); an empty value stays
empty. ``${HERE}`` is the recipe's folder and ``${CWD}`` the folder you run from. ``--set`` and
the environment override ``vars`` and ``paths`` alike; ``vars`` values are substituted as
written.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import yaml

from hodata import plainyaml
from hodata.errors import UsageError

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


def load(path, overrides: dict | None = None) -> dict:
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: pipeline file not found")
    try:
        doc = plainyaml.loads(path.read_text(), str(path))
    except plainyaml.YamlRefused as e:
        raise UsageError(str(e)) from None
    except yaml.YAMLError as e:
        raise UsageError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("stages"), list):
        raise UsageError(f"{path}: needs a 'stages' list")
    here, cwd = path.parent.resolve(), Path.cwd()
    plain, paths = doc.get("vars") or {}, doc.get("paths") or {}
    if not isinstance(plain, dict) or not isinstance(paths, dict):
        raise UsageError(f"{path}: 'vars' and 'paths' must be mappings (NAME: value)")
    if set(plain) & set(paths):
        raise UsageError(f"{path}: {', '.join(sorted(set(plain) & set(paths)))} in both 'vars' and 'paths'")
    variables = {"HERE": str(here), "CWD": str(cwd), **{k: str(v) for k, v in plain.items()},
                 **{k: _absolute(str(v), here) for k, v in paths.items()}}
    outside = {k: os.environ[k] for k in variables if k in os.environ and k not in ("HERE", "CWD")}
    outside.update({k: str(v) for k, v in (overrides or {}).items()})
    variables.update({k: _absolute(v, cwd) if k in paths else v for k, v in outside.items()})

    def sub(x):
        if isinstance(x, str):
            def repl(m):
                if m.group(1) not in variables:
                    raise UsageError(f"{path}: undefined variable ${{{m.group(1)}}}")
                return variables[m.group(1)]
            return _VAR.sub(repl, x)
        if isinstance(x, list):
            return [sub(v) for v in x]
        if isinstance(x, dict):
            return {k: sub(v) for k, v in x.items()}
        return x

    stages = []
    for i, st in enumerate(doc["stages"]):
        if not isinstance(st, dict) or ("hodata" in st) == ("python" in st):
            raise UsageError(f"{path}: stage {i + 1} needs exactly one of 'hodata' or 'python' (an argument list)")
        stages.append(sub(st))
    return {"name": doc.get("name", path.stem), "vars": variables, "stages": stages, "path": path, "here": here}


def _absolute(value: str, base: Path) -> str:
    """``value`` as an absolute path against ``base``; empty values and URLs stay as they are."""
    if not value or "://" in value:
        return value
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else base / p)


def is_done(stage: dict, here: Path | None = None) -> bool:
    """Every ``done_when`` path exists (relative ones under ``here``, the recipe's folder)."""
    marks = stage.get("done_when") or []
    return bool(marks) and all((Path(here or ".") / m).exists() for m in marks)


def run(path, overrides: dict | None = None, dry_run: bool = False, only: list[str] | None = None) -> int:
    p = load(path, overrides)
    print(f"[pipeline] {p['name']}: {len(p['stages'])} stages")
    pending = 0
    for i, st in enumerate(p["stages"], 1):
        name = st.get("name", f"stage {i}")
        if only and name not in only:
            continue
        if is_done(st, p["here"]):
            print(f"[pipeline] {i}. {name}: done, skipped")
            continue
        argv = ([sys.executable, "-m", "hodata"] + [str(a) for a in st["hodata"]] if "hodata" in st
                else [sys.executable] + [str(a) for a in st["python"]])
        shown = " ".join(argv[1:] if "python" in st else ["hodata"] + argv[3:])
        print(f"[pipeline] {i}. {name}: {shown}")
        if dry_run:
            pending += 1
            continue
        t = time.time()
        rc = subprocess.call(argv, cwd=p["here"] / st.get("cwd", "."))
        if rc != 0:
            print(f"[pipeline] {i}. {name}: failed with exit code {rc}; fix it and rerun (finished stages are skipped)")
            return rc
        print(f"[pipeline] {i}. {name}: finished in {time.time() - t:.1f} s")
    if dry_run:
        print(f"[pipeline] {p['name']}: dry run, nothing ran; {pending} stage(s) would run")
    else:
        print(f"[pipeline] {p['name']}: complete")
    return 0
