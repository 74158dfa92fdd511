"""``python -m hodata.model.evaluate --checkpoint RUN/final.pt --data OUTPUT_DIR --out DIR``.

Predictions for every sample of the output (eval loader: each sample once, in index order) and
the scores: root-relative hand error, AUC and PCK (``pck.png``), object Chamfer, and with
``--contact`` the maximum penetration depth and intersection volume (predicted hand closed at
the wrist, predicted object mesh). Predictions are written in each sample's own camera frame
(mirrored left hands are mirrored back; ``predictions.npz`` records which were).

The network predicts root-relative meshes, so the files that need absolute positions add the
**ground-truth root joint**: for an HO-3D ``evaluation`` output ``pred.json`` (the released root
of each frame), for a DexYCB S0–S3 output the toolkit's result file (mm). The DexYCB "absolute"
MPJPE computed from that file is therefore an absolute error *with the GT root*, equal to the
root-relative one; ``scores.json`` says so (``absolute_uses_gt_root``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from hodata import protocols, remote
from hodata.output import Output
from .checkpoint import load_checkpoint
from .config import ModelConfig
from .network import CollaborativeNet
from .scoring import plot_pck, predict, score
from .train import default_device, make_loader, mano_model


def evaluate_network(net, cfg: dict, data_dir, out_dir, contact: bool = False, device=None) -> dict:
    """Predict every sample of ``data_dir`` with ``net`` and write the scores and result files."""
    device = torch.device(device or default_device())
    net = net.to(device)
    p = predict(net, make_loader(cfg, [data_dir], "eval"), device, contact=contact, keep_meshes=True)
    scores = score(p)
    keys, J, V, O = p["keys"], p["joints"], p["verts"], p["obj_verts"]
    R, HR = p["root3d"], p["has_root3d"].astype(bool)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "predictions.npz", keys=np.array(keys), joints_rel=J, verts_rel=V, object_verts_rel=O,
                        flipped=p["flipped"].astype(bool), frame=np.array("sample camera, root-relative, metres"))
    output = Output.open(data_dir)
    for proto in protocols.for_output(output.manifest):  # submission files of the benchmark, if any
        scores.update(proto.write_submission(out, output, keys, J + R[:, None], V + R[:, None], HR))
    plot_pck(scores, out / "pck.png")
    (out / "scores.json").write_text(json.dumps(scores, indent=1) + "\n")
    return scores


def run(checkpoint, data_dir, out_dir, contact: bool = False, batch_size: int = 16, num_workers: int = 2,
        device=None) -> dict:
    ck = load_checkpoint(checkpoint)
    cfg = dict(ck["config"])
    cfg["loader"] = {**cfg.get("loader", {}), "batch_size": batch_size, "num_workers": num_workers}
    net = CollaborativeNet(mano_model(cfg), ModelConfig.from_dict(ck["model_config"]))
    net.load_state_dict(ck["model"])
    return evaluate_network(net, cfg, data_dir, out_dir, contact, device)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hodata.model.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--data", required=True, type=remote.location, help="an output folder or its URL")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--contact", action="store_true", help="also penetration depth and intersection volume (slow)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    a = ap.parse_args(argv)
    s = run(a.checkpoint, a.data, a.out, a.contact, a.batch_size, a.workers, a.device)
    print(json.dumps({k: v for k, v in s.items() if k != "hand_pck_curve"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
