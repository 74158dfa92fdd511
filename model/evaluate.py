"""``python -m model.evaluate --checkpoint RUN/final.pt --data OUTPUT_DIR --out DIR``.

Predictions for every sample of the output (eval loader: each sample once, in index order) and
the scores: root-relative hand error and AUC, object Chamfer, and with ``--contact`` the maximum
penetration depth and intersection volume (predicted hand closed at the wrist, predicted object
mesh). For an HO-3D ``evaluation`` output it also writes ``pred.json`` (absolute = predicted
root-relative joints/vertices + the released root joint, converted for the challenge), for a
DexYCB S0–S3 output the toolkit's result file (absolute = prediction + GT root, mm).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from hodata import evaluation
from model.config import ModelConfig
from model.network import CollaborativeNet
from model.scoring import predict, score
from model.train import make_loader, mano_model


def run(checkpoint, data_dir, out_dir, contact: bool = False, batch_size: int = 16, num_workers: int = 2) -> dict:
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    cfg = dict(ck["config"])
    cfg["loader"] = {**cfg.get("loader", {}), "batch_size": batch_size, "num_workers": num_workers}
    net = CollaborativeNet(mano_model(cfg), ModelConfig.from_dict(ck["model_config"]))
    net.load_state_dict(ck["model"])
    p = predict(net, make_loader(cfg, [data_dir], "eval"), contact=contact, keep_meshes=True)
    scores = score(p)
    keys, J, V, O = p["keys"], p["joints"], p["verts"], p["obj_verts"]
    R, HR = p["root3d"], p["has_root3d"].astype(bool)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "predictions.npz", keys=np.array(keys), joints_rel=J, verts_rel=V, object_verts_rel=O)
    manifest = json.loads((Path(data_dir) / "manifest.json").read_text())
    if manifest["dataset"] == "ho3d" and manifest["preset"] == "evaluation":
        if not HR.all():
            raise SystemExit("HO-3D evaluation output without root joints; cannot write pred.json")
        evaluation.write_ho3d_pred(out / "pred.json", J + R[:, None], V + R[:, None])
    if manifest["dataset"] == "dexycb" and not manifest["filters"][1:]:
        plan = {r["key"]: r["plan_index"] for r in
                pq.read_table(Path(data_dir) / "index.parquet", columns=["key", "plan_index"]).to_pylist()}
        with open(out / "dexycb_results.txt", "w") as f:
            for k, j, r, good in zip(keys, J, R, HR):
                if good:
                    f.write(",".join([str(plan[k])] + [f"{x:.4f}" for x in ((j + r) * 1000).reshape(-1)]) + "\n")
    (out / "scores.json").write_text(json.dumps(scores, indent=1) + "\n")
    return scores


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--contact", action="store_true", help="also penetration depth and intersection volume (slow)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    print(json.dumps(run(a.checkpoint, a.data, a.out, a.contact, a.batch_size, a.workers)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
