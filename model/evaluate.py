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
import os
import sys
from pathlib import Path

import numpy as np
import torch

from hodata import protocols, remote
from hodata.errors import UsageError
from hodata.output import Output
from .checkpoint import CheckpointError, load_checkpoint
from .config import ModelConfig
from .network import CollaborativeNet
from .scoring import plot_pck, predict, score
from .train import default_device, make_loader, mano_model


def evaluate_network(net, cfg: dict, data_dir, out_dir, contact: bool = False, device=None) -> dict:
    """Predict every sample of ``data_dir`` with ``net`` and write the scores and result files."""
    from hodata import ranks

    device = torch.device(device or default_device())
    net = net.to(device)
    # Under torchrun every rank predicts its contiguous block and predict() gathers them, so each
    # rank holds every sample once; only rank 0 writes the files.
    p = predict(net, make_loader(cfg, [data_dir], "eval"), device, contact=contact, keep_meshes=True)
    scores = score(p)
    if ranks.rank_world()[0] != 0:
        return scores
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
    from hodata import ranks

    ranks.start_from_env()  # torchrun: one process group, each sample scored by one rank
    ck = load_checkpoint(checkpoint)
    cfg = dict(ck["config"])
    cfg["loader"] = {**cfg.get("loader", {}), "batch_size": batch_size, "num_workers": num_workers}
    try:
        mcfg = ModelConfig.from_dict(ck["model_config"])
    except (TypeError, ValueError) as e:
        raise UsageError(f"checkpoint {checkpoint}: its model configuration is not this version's ({e})") from None
    net = CollaborativeNet(mano_model(cfg), mcfg)
    try:
        net.load_state_dict(ck["model"])
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise UsageError(f"checkpoint {checkpoint}: its weights do not fit the model it names "
                         f"({first[1].strip() if len(first) > 1 else first[0]})") from None
    try:
        return evaluate_network(net, cfg, data_dir, out_dir, contact, device)
    finally:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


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
    try:
        s = run(a.checkpoint, a.data, a.out, a.contact, a.batch_size, a.workers, a.device)
    except (UsageError, CheckpointError) as e:  # the user's to fix: one line, exit 2
        print(f"hodata.model.evaluate: error: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(rounded({k: v for k, v in s.items() if k != "hand_pck_curve"})))
    return 0


def rounded(scores: dict, digits: int = 4) -> dict:
    """Scores for people: floats to ``digits`` significant figures (the files keep full precision)."""
    return {k: float(f"{v:.{digits}g}") if isinstance(v, float) else v for k, v in scores.items()}


if __name__ == "__main__":
    raise SystemExit(main())
