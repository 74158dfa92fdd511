"""The DexYCB hand-pose-estimation protocol (the dex-ycb-toolkit's HPE evaluation): a result
file of sample index + 63 numbers (mm, camera frame, standard joint order) per line; the ground
truth is every annotated sample of the converted split; absolute, root-relative and Procrustes
MPJPE and AUC over 0–50 mm at 100 thresholds; every annotated sample must be in the results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hodata import metrics
from hodata.errors import UsageError

NAME = "dexycb"
DEXYCB_THRESHOLDS_MM = np.linspace(0.0, 50.0, 100)
RESULTS_FILE = "dexycb_results.txt"
SCORES_FILE = "dexycb_hpe.json"


def read_dexycb_results(path) -> dict[int, np.ndarray]:
    """Result file lines: sample index, then 63 numbers (x1,y1,z1 ... x21,y21,z21) in mm."""
    out = {}
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise UsageError(f"--results {path}: not readable ({e})") from None
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            raise UsageError(f"{path}:{n}: non-numeric value") from None
        if len(vals) != 64 or not float(vals[0]).is_integer():
            raise UsageError(f"{path}:{n}: expected a sample index and 63 numbers, got {len(vals)} values")
        out[int(vals[0])] = np.asarray(vals[1:]).reshape(21, 3)
    return out


def dexycb_ground_truth(split_dir) -> dict[int, np.ndarray]:
    """Sample index (plan_index) -> GT joints in mm, for every sample of a converted DexYCB
    S0–S3 output that has a hand annotation (the toolkit's GT set)."""
    from hodata.npio import npy_load
    from hodata.output import Output
    from hodata.tario import iter_tar_samples

    try:
        out = Output.open(split_dir)
    except UsageError as e:
        raise UsageError(f"--split-dir {split_dir}: {e}") from None
    m = out.manifest
    if m.get("dataset") != "dexycb" or m.get("filters", [{}])[1:]:
        raise UsageError(f"--split-dir {split_dir}: not an unfiltered DexYCB S0–S3 output ({m.get('dataset')} {m.get('preset')})")
    if m["counts"]["rejected"]:
        raise UsageError(f"--split-dir {split_dir}: {m['counts']['rejected']} samples were rejected at conversion; the GT "
                         "set would be incomplete")
    wanted = {r["key"]: r["plan_index"] for r in out.index(["key", "plan_index", "has_hand3d"]).to_pylist()
              if r["has_hand3d"]}
    gt = {}
    for shard, _ in out.shards:
        for key, fields in iter_tar_samples(out.shard_file(shard)):
            if key in wanted:
                gt[wanted[key]] = npy_load(fields["joints3d.npy"]).astype(np.float64) * 1000.0
    return gt


def evaluate_dexycb(results: dict[int, np.ndarray], gt: dict[int, np.ndarray]) -> dict:
    missing = sorted(set(gt) - set(results))
    if missing:
        raise UsageError(f"results lack {len(missing)} annotated samples (first: {missing[:5]})")
    idx = sorted(gt)
    P = np.stack([results[i] for i in idx])
    G = np.stack([gt[i] for i in idx])
    t = DEXYCB_THRESHOLDS_MM
    errs = {"absolute": metrics.point_errors(P, G), "root_relative": metrics.root_relative_errors(P, G),
            "procrustes": np.stack([metrics.point_errors(metrics.procrustes_align(p, g), g) for p, g in zip(P, G)])}
    out = {"samples": len(idx)}
    for k, e in errs.items():
        out[f"{k}_mpjpe_mm"] = metrics.mean_error(e)
        out[f"{k}_auc"] = metrics.auc(e, t)
        out[f"{k}_pck"] = metrics.pck(e, t).mean(0).tolist()
    out["thresholds_mm"] = t.tolist()
    return out


def applies_to(manifest: dict) -> bool:
    """An unfiltered DexYCB S0–S3 output (the toolkit's splits; DexYCB⁻ has no official result file)."""
    return manifest.get("dataset") == "dexycb" and not manifest.get("filters", [{}])[1:]


def write_submission(out_dir, output, keys, joints, verts, has_root) -> dict:
    """The toolkit's result file from absolute predictions (metres in; mm out)."""
    plan = {r["key"]: r["plan_index"] for r in output.index(["key", "plan_index"]).to_pylist()}
    with open(Path(out_dir) / RESULTS_FILE, "w") as f:
        for k, j, good in zip(keys, joints, has_root):
            if good:
                f.write(",".join([str(plan[k])] + [f"{x:.4f}" for x in (np.asarray(j) * 1000).reshape(-1)]) + "\n")
    return {"absolute_uses_gt_root": True}


def run_cli(args) -> int:
    if args.results is None or args.split_dir is None:
        raise UsageError("eval dexycb needs --results and --split-dir")
    res = evaluate_dexycb(read_dexycb_results(args.results), dexycb_ground_truth(args.split_dir))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / SCORES_FILE).write_text(json.dumps(res, indent=1) + "\n")
    for k in ("absolute", "root_relative", "procrustes"):
        print(f"{k:<14} MPJPE {res[f'{k}_mpjpe_mm']:8.4f} mm   AUC {res[f'{k}_auc']:.4f}")
    print(f"({res['samples']} annotated samples)")
    return 0
