"""Does the model learn? Train the learnability recipe (pipelines/learnability.yaml) on generated
ObMan and score it in eval mode on held-out data against trivial baselines.

Data (all generated, ``hodata generate obman`` layout, converted with ``hodata convert``):
* train: the ObMan ``train`` split of seed 0 (categories bottle, mug, knife; 1,200 samples);
* held-out, seen categories: the ``train`` split of another seed (new samples, new model ids of
  the same categories), never trained on (96 samples);
* held-out, unseen categories: the ``test`` split of seed 0 (cellphone, jar; 96 samples).

Reported per held-out set, eval mode: hand error (root-relative MPJPE, mm) and object Chamfer
(mm²) of (a) the recipe's model, (b) the same model without exchange (``exchange: none``), (c)
the mean predictor: the training set's mean root-relative joints and the training object point
set with the smallest mean Chamfer to all others (the best constant shape of the training set),
scored through the same evaluation code. For (a), also each message switched off at test time
(its gate set to 0, the rest as trained): what the trained network takes from it. With
``--finetune``, also DexYCB⁻ fine-tuning from the ObMan checkpoint against training from scratch
for the same steps.

    python benchmarks/bench_learn.py [--steps N] [--seeds 0 1 2] [--train-samples 1200] [--finetune]

Last line: one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "pipelines" / "learnability.yaml"


def hodata(*args) -> None:
    subprocess.run([sys.executable, "-m", "hodata", *map(str, args)], check=True, stdout=subprocess.DEVNULL)


def make_data(work: Path, train: int, heldout: int, dexycb: bool) -> dict:
    """Generate and convert the trees; returns the output folders."""
    from hodata.synthetic import obman

    out = {}
    obman.generate(work / "src0" / "obman", work / "src0" / "ShapeNetCore.v2", {"train": train, "val": 1, "test": heldout},
                   seed=0)
    obman.generate(work / "src1" / "obman", work / "src1" / "ShapeNetCore.v2", {"train": heldout, "val": 1, "test": 1},
                   seed=1)
    for name, src, split in (("train", "src0", "train"), ("seen", "src1", "train"), ("unseen", "src0", "test")):
        dst = work / f"obman-{name}"
        hodata("convert", "--dataset", "obman", "--root", work / src / "obman", "--shapenet-root",
               work / src / "ShapeNetCore.v2", "--split", split, "--out", dst, "--workers", 2, "--no-progress")
        out[name] = dst
    if dexycb:
        hodata("generate", "dexycb", "--out", work / "DexYCB", "--frames", 2)
        for split in ("minus-train", "minus-val"):
            hodata("convert", "--dataset", "dexycb", "--root", work / "DexYCB", "--split", split,
                   "--out", work / split, "--workers", 2, "--no-progress")
            out[split] = work / split
    return out


def mean_predictor(cfg: dict, net, train_dir):
    from model.baselines import mean_predictor as mp
    from model.train import make_loader

    return mp(net, make_loader(cfg, [train_dir], "eval"))


def score(net, cfg, data_dir) -> dict:
    from model.scoring import predict, score as score_
    from model.train import make_loader

    s = score_(predict(net, make_loader(cfg, [data_dir], "eval"), "cpu"))
    return {"hand_error_mm": round(s["hand_error_mm"], 2), "object_chamfer_mm2": round(s["object_chamfer_mm2"], 1)}


REUSE = False  # --reuse: a run whose final.pt exists is not trained again


def run(cfg: dict, out: Path, train_dirs, steps: int, seed: int, model: dict | None = None, init_from=None) -> Path:
    from model.train import train

    if REUSE and (out / "final.pt").is_file():
        print(f"  reused {out.name}", flush=True)
        return out / "final.pt"
    c = dict(cfg, out=str(out), train=[str(d) for d in train_dirs], eval=[], seed=seed, max_steps=steps)
    c["model"] = {**(cfg.get("model") or {}), **(model or {})}
    c["stages"] = cfg["stages"]  # the recipe's schedule, cut at ``steps``
    if init_from:
        c["init_from"] = str(init_from)
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(c, progress=False)
    print(f"  trained {out.name}: {steps} steps in {time.perf_counter() - t:.0f} s", flush=True)
    return out / "final.pt"


def load(cfg, path):
    from model.checkpoint import load_checkpoint
    from model.train import build_model

    ck = load_checkpoint(path)
    c = dict(cfg, **{"model": ck["config"].get("model", cfg.get("model"))})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = build_model(dict(c, init_from=str(path)))
    net.load_state_dict(ck["model"])
    return net.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the recipe's max_steps)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--train-samples", type=int, default=1200, help="generated ObMan training samples")
    ap.add_argument("--heldout-samples", type=int, default=96, help="held-out samples of each kind")
    ap.add_argument("--finetune", action="store_true", help="also DexYCB⁻ fine-tuning vs from scratch")
    ap.add_argument("--finetune-steps", type=int, default=None)
    ap.add_argument("--variants", default="model,none", help="comma-separated: model (the recipe), none, ...")
    ap.add_argument("--work", type=Path, default=None, help="keep data and runs here (default: a temp folder)")
    ap.add_argument("--threads", type=int, default=2, help="torch compute threads")
    ap.add_argument("--reuse", action="store_true", help="keep runs of --work whose final.pt exists")
    a = ap.parse_args(argv)
    global REUSE
    REUSE = a.reuse
    sys.path.insert(0, str(ROOT))
    torch.set_num_threads(a.threads)
    cfg = yaml.safe_load(RECIPE.read_text())
    steps = a.steps or int(cfg["max_steps"])
    work = a.work or Path(tempfile.mkdtemp(prefix="hodata-bench-learn-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = make_data(work, a.train_samples, a.heldout_samples, a.finetune)
    print(f"data ready in {time.perf_counter() - t0:.0f} s: {work}", flush=True)
    variants = {"model": {}, "none": {"exchange": "none"}, "P1": {"iterations": 1},
                "attached": {"detach_meshes": False}}
    results = {"steps": steps, "seeds": a.seeds, "recipe": str(RECIPE.relative_to(ROOT))}
    for seed in a.seeds:
        for name in a.variants.split(","):
            ck = run(cfg, work / f"obman-{name}-s{seed}", [data["train"]], steps, seed, variants[name])
            net = load(cfg, ck)
            for split in ("seen", "unseen", "train"):
                results.setdefault(name, {}).setdefault(split, []).append(score(net, cfg, data[split]))
            if name == "model" and hasattr(net, "gate_hand"):
                # what each message does in the trained network: its gate set to 0 at test time
                for off, gate in (("hand_to_object_off", net.gate_hand), ("object_to_hand_off", net.gate_obj)):
                    kept = float(gate.detach())
                    with torch.no_grad():
                        gate.fill_(0.0)
                    for split in ("seen", "unseen"):
                        results.setdefault(f"model_{off}", {}).setdefault(split, []).append(score(net, cfg, data[split]))
                    with torch.no_grad():
                        gate.fill_(kept)
            if name == "model" and seed == a.seeds[0]:
                mp = mean_predictor(cfg, net, data["train"])
                results["mean_predictor"] = {s: score(mp, cfg, data[s]) for s in ("seen", "unseen", "train")}
            print(f"  {name} seed {seed}: " + json.dumps({s: results[name][s][-1] for s in ("seen", "unseen")}),
                  flush=True)
    if a.finetune:
        fsteps = a.finetune_steps or steps // 2
        dcfg = dict(cfg, model={**(cfg.get("model") or {}), "object_classes": 20})
        for seed in a.seeds:
            pre = work / f"obman-model-s{seed}" / "final.pt"
            for name, init in (("pretrained", pre), ("scratch", None)):
                ck = run(dcfg, work / f"dexycb-{name}-s{seed}", [data["minus-train"]], fsteps, seed, init_from=init)
                results.setdefault(f"dexycb_minus_{name}", []).append(score(load(dcfg, ck), dcfg, data["minus-val"]))
    for name in list(results):
        if isinstance(results[name], dict) and all(isinstance(v, list) for v in results[name].values()):
            results[name + "_mean"] = {s: {k: round(float(np.mean([r[k] for r in v])), 2) for k in v[0]}
                                       for s, v in results[name].items()}
    if "model_mean" in results:
        mp = results["mean_predictor"]
        results["hand_ratio_to_mean_predictor"] = {
            s: round(results["model_mean"][s]["hand_error_mm"] / mp[s]["hand_error_mm"], 3) for s in ("seen", "unseen")}
        results["chamfer_ratio_to_mean_shape"] = {
            s: round(results["model_mean"][s]["object_chamfer_mm2"] / mp[s]["object_chamfer_mm2"], 3)
            for s in ("seen", "unseen")}
    results["wall_s"] = round(time.perf_counter() - t0)
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
