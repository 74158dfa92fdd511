"""The HO-3D challenge protocol (v2 and v3: one evaluation script, its frame count per release):
``pred.json`` (writing it from hodata-convention predictions)
and the challenge's scores, reproducing the official evaluation script's behaviour — Procrustes
with reflection allowed and separate fits for joints and vertices, scale/translation alignment on
wrist→middle-1, F-scores with strict < at 5 and 15 mm on aligned and unaligned vertices, PCK with
<= on 100 thresholds over 0–5 cm, AUC normalised by the range, means in cm."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hodata import conventions, metrics
from hodata.errors import UsageError

NAME = "ho3d"
HO3D_EVAL_FRAMES = 11524  # v2
EVAL_FRAMES = {"v2": 11524, "v3": 20137}  # evaluation.txt lines of each release (the toolkit's db_size)
HO3D_THRESHOLDS = np.linspace(0.0, 0.05, 100)     # metres
HO3D_KEYS = ("xyz_mean3d", "xyz_auc3d", "xyz_procrustes_al_mean3d", "xyz_procrustes_al_auc3d",
             "xyz_scale_trans_al_mean3d", "xyz_scale_trans_al_auc3d", "mesh_mean3d", "mesh_auc3d",
             "mesh_al_mean3d", "mesh_al_auc3d", "f_score_5", "f_al_score_5", "f_score_15", "f_al_score_15")
# In the HO-3D order, the scale/translation alignment uses the wrist (0) and middle 1 (4).
HO3D_ROOT, HO3D_SCALE_REF = 0, 4
C = conventions.OPENGL_TO_OPENCV


def _load_json(path: Path, what: str):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UsageError(f"{what} {path}: not found") from None
    except (OSError, ValueError) as e:
        raise UsageError(f"{what} {path}: not readable JSON ({e})") from None


def write_ho3d_pred(path, joints, verts) -> None:
    """``pred.json`` from predictions in hodata's convention (OpenCV, standard joint order,
    metres), in ``evaluation.txt`` order: converted to OpenGL and the HO-3D joint order."""
    joints = np.asarray(joints, np.float64)
    verts = np.asarray(verts, np.float64)
    if joints.shape[1:] != (21, 3) or verts.shape[1:] != (778, 3) or len(joints) != len(verts):
        raise ValueError(f"expected (N, 21, 3) joints and (N, 778, 3) vertices, got {joints.shape}, {verts.shape}")
    to_ho3d = list(conventions.inverse_order(conventions.HO3D_TO_STANDARD))
    xyz = (joints[:, to_ho3d] @ C.T).round(5).tolist()
    mesh = (verts @ C.T).round(5).tolist()
    Path(path).write_text(json.dumps([xyz, mesh]))


def evaluate_ho3d(pred, gt_xyz, gt_verts, expected_frames: int | None = HO3D_EVAL_FRAMES,
                  version: str = "v2") -> dict:
    """The HO-3D challenge scores (official key names; means in cm, AUC and F as fractions)."""
    if not (isinstance(pred, list) and len(pred) == 2):
        raise UsageError("pred.json must be a list [xyz_list, verts_list]")
    xyz_p, verts_p = pred
    n = len(gt_xyz)
    if len(gt_verts) != n or len(xyz_p) != n or len(verts_p) != n:
        raise UsageError(f"frame counts differ: pred {len(xyz_p)}/{len(verts_p)}, gt {n}/{len(gt_verts)}")
    if expected_frames is not None and n != expected_frames:
        other = [v for v, k in EVAL_FRAMES.items() if k == n and v != version]
        hint = f": these are {other[0]} files — pass --version {other[0]} (v2 and v3 never mix)" if other else \
            " (use --frames to override)"
        raise UsageError(f"HO-3D {version} evaluation has {expected_frames} frames, got {n}{hint}")
    if n and np.asarray(verts_p[0]).shape != np.asarray(gt_verts[0]).shape:
        raise UsageError("predicted meshes do not have the ground truth's 778 vertices; the official evaluator's "
                         "fallback for that case (mesh scores -1, joint-fit alignment) is not reproduced")
    err = {k: [] for k in ("xyz", "xyz_pa", "xyz_st", "mesh", "mesh_pa")}
    fs = {k: [] for k in ("f5", "f15", "f5_al", "f15_al")}
    for i in range(n):
        gj, pj = np.asarray(gt_xyz[i], np.float64), np.asarray(xyz_p[i], np.float64)
        gv, pv = np.asarray(gt_verts[i], np.float64), np.asarray(verts_p[i], np.float64)
        err["xyz"].append(metrics.point_errors(pj, gj))
        err["xyz_pa"].append(metrics.point_errors(metrics.procrustes_align(pj, gj), gj))
        err["xyz_st"].append(metrics.point_errors(metrics.align_scale_translation(pj, gj, HO3D_ROOT, HO3D_SCALE_REF), gj))
        pv_al = metrics.procrustes_align(pv, gv)  # its own fit, not the joints'
        err["mesh"].append(metrics.point_errors(pv, gv))
        err["mesh_pa"].append(metrics.point_errors(pv_al, gv))
        fs["f5"].append(metrics.fscore(gv, pv, 0.005)[0])
        fs["f15"].append(metrics.fscore(gv, pv, 0.015)[0])
        fs["f5_al"].append(metrics.fscore(gv, pv_al, 0.005)[0])
        fs["f15_al"].append(metrics.fscore(gv, pv_al, 0.015)[0])
    e = {k: np.asarray(v) for k, v in err.items()}
    t = HO3D_THRESHOLDS
    scores = {
        "xyz_mean3d": 100 * metrics.mean_error(e["xyz"]), "xyz_auc3d": metrics.auc(e["xyz"], t),
        "xyz_procrustes_al_mean3d": 100 * metrics.mean_error(e["xyz_pa"]),
        "xyz_procrustes_al_auc3d": metrics.auc(e["xyz_pa"], t),
        "xyz_scale_trans_al_mean3d": 100 * metrics.mean_error(e["xyz_st"]),
        "xyz_scale_trans_al_auc3d": metrics.auc(e["xyz_st"], t),
        "mesh_mean3d": 100 * metrics.mean_error(e["mesh"]), "mesh_auc3d": metrics.auc(e["mesh"], t),
        "mesh_al_mean3d": 100 * metrics.mean_error(e["mesh_pa"]), "mesh_al_auc3d": metrics.auc(e["mesh_pa"], t),
        "f_score_5": float(np.mean(fs["f5"])), "f_al_score_5": float(np.mean(fs["f5_al"])),
        "f_score_15": float(np.mean(fs["f15"])), "f_al_score_15": float(np.mean(fs["f15_al"])),
    }
    return scores


def ho3d_paper_line(scores: dict) -> str:
    return (f"HO-3D v2: PA mesh error {10 * scores['mesh_al_mean3d']:.2f} mm, PA joint error "
            f"{10 * scores['xyz_procrustes_al_mean3d']:.2f} mm, F@5 {100 * scores['f_al_score_5']:.1f} %, "
            f"F@15 {100 * scores['f_al_score_15']:.1f} %")


def write_ho3d_scores(out_dir, scores: dict) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scores.txt").write_text("".join(f"{k}: {scores[k]:f}\n" for k in HO3D_KEYS))
    (out / "scores.json").write_text(json.dumps({k: scores[k] for k in HO3D_KEYS}, indent=1) + "\n")


def run_ho3d(pred_path, gt_xyz_path, gt_verts_path, out_dir, expected_frames=HO3D_EVAL_FRAMES, version="v2") -> dict:
    scores = evaluate_ho3d(_load_json(pred_path, "--pred"), _load_json(gt_xyz_path, "--gt-xyz"),
                           _load_json(gt_verts_path, "--gt-verts"), expected_frames, version)
    write_ho3d_scores(out_dir, scores)
    return scores




def applies_to(manifest: dict) -> bool:
    """Predictions of this output are a challenge submission: the HO-3D ``evaluation`` preset."""
    return manifest.get("dataset") == "ho3d" and manifest.get("preset") == "evaluation"


def write_submission(out_dir, output, keys, joints, verts, has_root) -> dict:
    """``pred.json`` from absolute predictions (hodata convention, index order)."""
    if not np.asarray(has_root).all():
        raise UsageError("HO-3D evaluation output without root joints; cannot write pred.json")
    write_ho3d_pred(Path(out_dir) / "pred.json", joints, verts)
    version = output.manifest.get("dataset_version", "v2")
    expected = EVAL_FRAMES.get(version)
    complete = len(keys) == expected
    return {"pred_json_uses_gt_root": True, "ho3d_version": version,
            "pred_json_frames": len(keys), "pred_json_complete": complete,
            "challenge": f"HO-3D {version} (CodaLab competition {'4318' if version == 'v2' else '4393'})"}


def run_cli(args) -> int:
    for opt in ("pred", "gt_xyz", "gt_verts", "out"):
        if getattr(args, opt) is None:
            raise UsageError(f"eval ho3d needs --{opt.replace('_', '-')}")
    frames = args.frames if args.frames is not None else EVAL_FRAMES[args.version]
    scores = run_ho3d(args.pred, args.gt_xyz, args.gt_verts, args.out, expected_frames=frames, version=args.version)
    for k in HO3D_KEYS:
        print(f"{k}: {scores[k]:f}")
    print(ho3d_paper_line(scores))
    return 0
