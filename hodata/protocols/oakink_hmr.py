"""The OakInk-Image hand-mesh-recovery protocol (the official OakInk-HMR benchmark): trained on
``sp*-trainval``, scored on the ``sp*-test`` list.

Its methods lift their 2.5-D output to the camera with the ground truth's root joint, so the
reported MPJPE is **root-aligned**: the prediction translated so that its root joint lies on the
ground truth's. The root is joint 9 (middle MCP) for the IntegralPose and RLE rows of the
published table and joint 0 (wrist) for I2L-MeshNet; ``--root-joint`` picks it (default 9).
Scores, in millimetres: MPJPE and MPVPE (the 778 vertices, moved with the same root offset),
PA-MPJPE and PA-MPVPE (similarity Procrustes, each fitted on its own point set), and the area
under the PCK curve over 0–50 mm at 20 thresholds.

Results: an ``.npz`` with ``keys`` (the output's sample keys), ``joints3d`` (N, 21, 3) and
optionally ``hand_verts`` (N, 778, 3), metres, camera frame, standard joint order. Every sample
of the test output must be scored.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hodata import metrics
from hodata.errors import UsageError

NAME = "oakink"
THRESHOLDS_MM = np.linspace(0.0, 50.0, 20)
RESULTS_FILE = "oakink_results.npz"
SCORES_FILE = "oakink_hmr.json"
ROOT_JOINTS = (9, 0)


def read_results(path) -> dict[str, dict]:
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = [str(k) for k in z["keys"]]
            joints = np.asarray(z["joints3d"], np.float64)
            verts = np.asarray(z["hand_verts"], np.float64) if "hand_verts" in z.files else None
    except (OSError, ValueError, KeyError) as e:
        raise UsageError(f"--results {path}: not an npz with keys and joints3d ({e})") from None
    if joints.shape != (len(keys), 21, 3) or (verts is not None and verts.shape != (len(keys), 778, 3)):
        raise UsageError(f"--results {path}: joints3d {joints.shape} / hand_verts "
                         f"{None if verts is None else verts.shape} do not fit {len(keys)} keys")
    return {k: {"joints": joints[i], "verts": None if verts is None else verts[i]} for i, k in enumerate(keys)}


def ground_truth(split_dir) -> dict[str, dict]:
    """Key -> GT joints and vertices (metres) of every sample of a converted OakInk test output."""
    from hodata.npio import npy_load
    from hodata.output import Output
    from hodata.tario import iter_tar_samples

    try:
        out = Output.open(split_dir)
    except UsageError as e:
        raise UsageError(f"--split-dir {split_dir}: {e}") from None
    if not applies_to(out.manifest):
        raise UsageError(f"--split-dir {split_dir}: not an OakInk sp*-test output "
                         f"({out.manifest.get('dataset')} {out.manifest.get('preset')})")
    if out.manifest["counts"]["rejected"]:
        raise UsageError(f"--split-dir {split_dir}: {out.manifest['counts']['rejected']} samples were rejected at "
                         "conversion; the test set would be incomplete")
    gt = {}
    for shard, _ in out.shards:
        for key, f in iter_tar_samples(out.shard_file(shard)):
            gt[key] = {"joints": npy_load(f["joints3d.npy"]).astype(np.float64),
                       "verts": npy_load(f["hand_verts.npy"]).astype(np.float64)}
    return gt


def evaluate(results: dict, gt: dict, root_joint: int = 9) -> dict:
    if root_joint not in ROOT_JOINTS:
        raise UsageError(f"--root-joint {root_joint}: the benchmark's roots are 9 (middle MCP) and 0 (wrist)")
    missing = sorted(set(gt) - set(results))
    if missing:
        raise UsageError(f"results lack {len(missing)} test samples (first: {missing[:3]})")
    keys = sorted(gt)
    errs = {"mpjpe": [], "pa_mpjpe": [], "mpvpe": [], "pa_mpvpe": []}
    with_verts = all(results[k]["verts"] is not None for k in keys)
    for k in keys:
        pj, gj = results[k]["joints"] * 1000, gt[k]["joints"] * 1000
        offset = gj[root_joint] - pj[root_joint]
        errs["mpjpe"].append(metrics.point_errors(pj + offset, gj))
        errs["pa_mpjpe"].append(metrics.point_errors(metrics.procrustes_align(pj, gj), gj))
        if with_verts:
            pv, gv = results[k]["verts"] * 1000, gt[k]["verts"] * 1000
            errs["mpvpe"].append(metrics.point_errors(pv + offset, gv))
            errs["pa_mpvpe"].append(metrics.point_errors(metrics.procrustes_align(pv, gv), gv))
    out = {"samples": len(keys), "root_joint": root_joint, "units": "mm"}
    for name, e in errs.items():
        if e:
            out[f"{name}_mm"] = float(np.mean(e))
    out["auc_0_50mm"] = metrics.auc(np.stack(errs["mpjpe"]), THRESHOLDS_MM)
    out["thresholds_mm"] = THRESHOLDS_MM.tolist()
    return out


def applies_to(manifest: dict) -> bool:
    """An OakInk test output (the benchmark scores the sp*-test lists)."""
    return manifest.get("dataset") == "oakink" and str(manifest.get("preset", "")).endswith("-test")


def write_submission(out_dir, output, keys, joints, verts, has_root) -> dict:
    """The results file from absolute camera-frame predictions (metres)."""
    np.savez(Path(out_dir) / RESULTS_FILE, keys=np.asarray(keys), joints3d=np.asarray(joints, np.float32),
             hand_verts=np.asarray(verts, np.float32))
    return {"oakink_results_use_gt_root": True}


def run_cli(args) -> int:
    if args.results is None or args.split_dir is None:
        raise UsageError("eval oakink needs --results and --split-dir")
    res = evaluate(read_results(args.results), ground_truth(args.split_dir), getattr(args, "root_joint", 9))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / SCORES_FILE).write_text(json.dumps(res, indent=1) + "\n")
    line = f"MPJPE {res['mpjpe_mm']:.2f} mm (root joint {res['root_joint']}), PA-MPJPE {res['pa_mpjpe_mm']:.2f} mm"
    if "mpvpe_mm" in res:
        line += f", MPVPE {res['mpvpe_mm']:.2f} mm, PA-MPVPE {res['pa_mpvpe_mm']:.2f} mm"
    print(f"{line}, AUC(0-50 mm) {res['auc_0_50mm']:.3f} ({res['samples']} samples)")
    return 0
