"""Does the exchange help when a model fits a few fixed samples, judged in eval mode? And does
eval mode agree with train mode after the fit?

For each dataset (generated ObMan train, generated DexYCB⁻ minus-train) and seed: the first 4
samples of the output (one fixed batch, 64 px crops, no augmentation); the shipped default model
(``ModelConfig()`` with the dataset's object classes: P = 2, F = 64, L_asso balanced) and the
same model without exchange (``exchange: none``) — the same initial encoders and decoders — fit
that batch for ``--steps`` Adam steps at 1e-4 (the paper's rate) in train mode; then the
BatchNorm statistics are recalibrated on the batch as the trainer does (precise BN), and both
are scored on the batch: in eval mode (what evaluation sees) and in train mode (batch
statistics), hand MPJPE (mm, root-relative) and object Chamfer (mm², as the loss).

    python benchmarks/bench_overfit.py [--steps 80] [--seeds 0 1 2] [--threads 2]

Prints one line per run and the eval-mode ratios default / no exchange; the last line is one
JSON object with every figure.
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def hodata(*args) -> None:
    subprocess.run([sys.executable, "-m", "hodata", *map(str, args)], check=True, stdout=subprocess.DEVNULL)


def make_data(work: Path) -> dict:
    hodata("generate", "obman", "--out", work / "obman-src", "--frames", "4")
    hodata("convert", "--dataset", "obman", "--root", work / "obman-src" / "obman", "--shapenet-root",
           work / "obman-src" / "ShapeNetCore.v2", "--split", "train", "--out", work / "obman", "--no-progress")
    hodata("generate", "dexycb", "--out", work / "DexYCB", "--frames", "1")
    hodata("convert", "--dataset", "dexycb", "--root", work / "DexYCB", "--split", "minus-train", "--out",
           work / "dexycb-minus", "--no-progress")
    return {"obman": (work / "obman", 3), "dexycb-minus": (work / "dexycb-minus", 20)}  # 3 generated train categories


def fixed_batch(out: Path):
    from hodata.stream import LoaderConfig, make_loader, to_device

    loader = make_loader(LoaderConfig(dirs=[out], mode="eval", batch_size=4, num_workers=0, crop_size=64))
    return to_device(next(iter(loader)), "cpu")


def scores(net, batch) -> dict:
    from model.losses import MM, chamfer_squared

    with torch.no_grad():
        out = net(batch["image"])
    hand = float(((out["hand"]["joints"] - batch["joints3d_rel"]).norm(dim=-1) * MM).mean())
    gt = (batch["obj_points"] - batch["root3d"][:, None]) * MM
    obj = float(chamfer_squared(out["obj"]["verts"] * MM, gt).mean())
    return {"hand_mm": round(hand, 2), "chamfer_mm2": round(obj, 1)}


def fit(mano, batch, classes: int, seed: int, steps: int, exchange: str, **model) -> dict:
    from model.config import ModelConfig
    from model.losses import total_loss
    from model.network import CollaborativeNet
    from model.train import recalibrate_batchnorm

    torch.manual_seed(seed)
    cfg = ModelConfig(**{"object_classes": classes, "image_size": 64, "exchange": exchange, **model})
    net = CollaborativeNet(mano, cfg).train()
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], 1e-4)
    for _ in range(steps):
        loss, _ = total_loss(net(batch["image"]), batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    recalibrate_batchnorm(net, [batch], "cpu")
    # train mode on a copy: a train-mode forward pass moves the running statistics
    return {"eval": scores(copy.deepcopy(net).eval(), batch), "train": scores(copy.deepcopy(net).train(), batch)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    torch.set_num_threads(a.threads)
    warnings.simplefilter("ignore")
    from hodata.synthetic import synthetic_mano_model

    t0 = time.perf_counter()
    work = a.work or Path(tempfile.mkdtemp(prefix="hodata-bench-overfit-"))
    work.mkdir(parents=True, exist_ok=True)
    data = make_data(work)
    mano = synthetic_mano_model()
    res = {"steps": a.steps, "seeds": a.seeds, "runs": {}}
    for name, (out, classes) in data.items():
        batch = fixed_batch(out)
        for seed in a.seeds:
            for exchange in ("agcn", "none"):
                r = fit(mano, batch, classes, seed, a.steps, exchange)
                res["runs"].setdefault(name, {}).setdefault(exchange, []).append(r)
                print(f"{name} seed {seed} {exchange}: eval {r['eval']}, train {r['train']}", flush=True)
    summary = {}
    for name, by in res["runs"].items():
        m = {ex: {k: float(np.mean([r["eval"][k] for r in runs])) for k in ("hand_mm", "chamfer_mm2")}
             for ex, runs in by.items()}
        summary[name] = {
            "eval_mean": {ex: {k: round(v, 2) for k, v in d.items()} for ex, d in m.items()},
            "default_over_none": {k: round(m["agcn"][k] / m["none"][k], 3) for k in ("hand_mm", "chamfer_mm2")},
            "eval_over_train_max": round(max(r["eval"][k] / max(r["train"][k], 1e-9) for runs in by.values()
                                             for r in runs for k in ("hand_mm", "chamfer_mm2")), 3)}
        print(f"{name}: eval-mode default / no exchange: hand {summary[name]['default_over_none']['hand_mm']}x, "
              f"Chamfer {summary[name]['default_over_none']['chamfer_mm2']}x; eval / train at most "
              f"{summary[name]['eval_over_train_max']}x", flush=True)
    res["summary"] = summary
    res["wall_s"] = round(time.perf_counter() - t0)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
