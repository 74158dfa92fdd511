"""The associative loss's share of the gradient on the messages Φ at initialisation, over seeds
and batch sizes, for the fixed weight and for the gradient balance (the default).

    python benchmarks/bench_asso.py [--seeds 0 1 2] [--batches 4 16] [--crop 64]

Generated ObMan samples (a few dozen), the shipped model configuration (P = 2, F = 64) with the
synthetic MANO-shaped asset, train mode, one forward and the loss's own gradient norms
(``losses.total_loss`` logs ``asso_grad_share`` = weight × ‖∂L_asso/∂Φ‖ / ‖∂L_rec/∂Φ‖). Prints
a table (the one in model/README.md) and, last, a JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--batches", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--crop", type=int, default=64)
    a = ap.parse_args(argv)
    import subprocess

    from hodata.model.config import ModelConfig
    from hodata.model.losses import total_loss
    from hodata.model.network import CollaborativeNet
    from hodata.stream import LoaderConfig, make_loader, to_device
    from hodata.synthetic import obman
    from hodata.synthetic.mano_synth import synthetic_mano

    work = Path(tempfile.mkdtemp(prefix="hodata-bench-asso-"))
    obman.generate(work / "obman", work / "sn", {"train": max(a.batches) * 2, "val": 1, "test": 1}, seed=0)
    out = work / "train"
    subprocess.run([sys.executable, "-m", "hodata", "convert", "--dataset", "obman", "--root", str(work / "obman"),
                    "--shapenet-root", str(work / "sn"), "--split", "train", "--out", str(out), "--no-progress"],
                   check=True, stdout=subprocess.DEVNULL)
    mano = synthetic_mano()
    rows = []
    for balance in ("fixed", "gradient"):
        for batch in a.batches:
            loader = make_loader(LoaderConfig(dirs=[out], batch_size=batch, num_workers=0, crop_size=a.crop,
                                              augment=False, object_points=600))
            b = to_device(next(iter(loader)), "cpu")
            for seed in a.seeds:
                torch.manual_seed(seed)
                cfg = ModelConfig.from_dict({"asso_balance": balance, "object_classes": 8})
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    net = CollaborativeNet(mano, cfg)
                net.train()
                _, terms = total_loss(net(b["image"]), b, net.cfg)
                rows.append({"balance": balance, "batch": batch, "seed": seed,
                             "asso_grad_share": float(terms["asso_grad_share"]),
                             "asso_weight": float(terms["asso_weight"]), "asso": float(terms["asso"])})
    print(f"{'balance':9s} {'batch':>5s} {'seed':>4s} {'share':>10s} {'weight':>10s} {'L_asso':>7s}")
    for r in rows:
        print(f"{r['balance']:9s} {r['batch']:5d} {r['seed']:4d} {r['asso_grad_share']:10.2e} "
              f"{r['asso_weight']:10.3g} {r['asso']:7.3f}")
    for balance in ("fixed", "gradient"):
        s = [r["asso_grad_share"] for r in rows if r["balance"] == balance]
        print(f"{balance}: share from {min(s):.2e} to {max(s):.2e} (max/min {max(s) / min(s):.1f})")
    res = {"benchmark": "asso", "rows": rows}
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
