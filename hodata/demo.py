"""The embedded default job: generate a sample DexYCB tree, convert it, verify it, summarise."""

from __future__ import annotations

from pathlib import Path

from hodata.cli import main as cli


def run_demo(out: Path, workers: int = 2) -> int:
    out = Path(out)
    tree = out / "DexYCB"
    if not (tree / "calibration").is_dir():
        print(f"[demo] generating a sample DexYCB tree (subject 01, 100 sequences x 8 cameras x 1 frame) in {tree}")
        from hodata.fixtures import dexycb

        dexycb.generate(tree, subjects=(0,), frames_per_sequence=1, seed=0)
    steps = [
        ["convert", "--dataset", "dexycb", "--root", str(tree), "--split", "s0-train", "--out", str(out / "s0-train"),
         "--shard-size", "200", "--workers", str(workers), "--with", "depth,seg"],
        ["verify", str(out / "s0-train")],
        ["convert", "--dataset", "dexycb", "--root", str(tree), "--split", "minus-train", "--out",
         str(out / "minus-train"), "--shard-size", "200", "--workers", str(workers)],
        ["verify", str(out / "minus-train")],
        ["stats", str(out / "s0-train"), str(out / "minus-train"), "--out", str(out / "report")],
        ["inspect", str(out / "s0-train"), "--grid", "6", "--out", str(out / "inspect.png")],
    ]
    for argv in steps:
        print(f"[demo] hodata {' '.join(argv)}")
        rc = cli(argv)
        if rc != 0:
            print(f"[demo] failed with exit code {rc}")
            return rc
    import json

    for name in ("s0-train", "minus-train"):
        m = json.loads((out / name / "manifest.json").read_text())
        funnel = " -> ".join(f"{f['stage']} {f['count']}" for f in m["filters"])
        print(f"[demo] {name}: {m['counts']['written']} samples, {m['num_shards']} shards, "
              f"{m['counts']['rejected']} rejected; funnel: {funnel}")
    print(f"[demo] done: outputs in {out}/s0-train and {out}/minus-train, report {out}/report/report.html, "
          f"picture {out}/inspect.png")
    return 0
