"""Training from hodata shards: ``python -m model.train --config FILE`` (YAML).

A run is a list of stages (the paper's schedule: Adam 1e-4 for 400 epochs, then encoders frozen
and 1e-5 for 100); ObMan pretraining and each fine-tuning are runs of their own, a fine-tuning
run starting from the pretrained checkpoint (``init_from``). A run directory holds
``last.pt`` (full resume: model, optimiser, stage, epoch, step — the loader continues its stream
at that step), ``final.pt``, ``log.jsonl``, ``log.csv``, ``loss.png`` and ``eval.jsonl``.
Multi-GPU / multi-node: start it with ``torchrun``; ranks are taken from the environment.

Config keys (see ``pipelines/*.yaml``)::

    name, out, seed, mano_dir (or $HODATA_MANO_DIR; "synthetic" = the test asset, demos only),
    train: [output dirs], weights, eval: [output dirs], model: {ModelConfig fields},
    loader: {batch_size, num_workers, crop_size, epoch_batches, shuffle_buffer},
    stages: [{epochs, lr, freeze_encoders}], init_from, backbone_weights, eval_every, eval_batches,
    eval_contact (penetration + intersection volume, slow),
    checkpoint_every (steps), max_steps (optional cap for smoke runs)
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch
import yaml

from model.config import ModelConfig
from model.losses import total_loss
from model.network import CollaborativeNet


def load_config(path) -> dict:
    cfg = yaml.safe_load(Path(path).read_text())
    if not isinstance(cfg, dict):
        raise SystemExit(f"{path}: not a YAML mapping")
    return cfg


def mano_model(cfg: dict):
    """The right-hand MANO model: the user's files, or — only when asked for — the synthetic asset."""
    from hodata import mano

    src = cfg.get("mano_dir") or os.environ.get("HODATA_MANO_DIR")
    if src == "synthetic":
        from hodata.fixtures import mano_synth

        from hodata.files import cache_dir

        d = cache_dir("synthetic_mano") or Path(tempfile.mkdtemp(prefix="hodata-synthetic-mano-"))
        if not (d / "MANO_RIGHT.pkl").is_file():
            mano_synth.write_synthetic_mano(d)
        warnings.warn("using the synthetic MANO-shaped test asset: for tests and demos only, not a hand model",
                      stacklevel=2)
        return mano.load_mano(d / "MANO_RIGHT.pkl")
    return mano.load_models(src)["right"]


def build_model(cfg: dict) -> CollaborativeNet:
    mcfg = ModelConfig.from_dict({"image_size": cfg.get("loader", {}).get("crop_size", 256), **cfg.get("model", {})})
    net = CollaborativeNet(mano_model(cfg), mcfg)
    bw = cfg.get("backbone_weights")
    if bw:
        from model.resnet import load_backbone_weights

        for enc in net.encoders():
            load_backbone_weights(enc, bw)
    elif not cfg.get("init_from"):
        warnings.warn("no backbone_weights (ImageNet resnet18-f37072fd.pth): ResNet-18 encoders start from random "
                      "initialisation", stacklevel=2)
    return net


def _dist():
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def make_loader(cfg: dict, dirs, mode: str, stage: int = 0, start_step: int = 0):
    from hodata.stream import LoaderConfig, make_loader as mk

    lc = dict(cfg.get("loader", {}))
    return mk(LoaderConfig(dirs=list(dirs), mode=mode, weights=cfg.get("weights") if mode == "train" else None,
                           batch_size=lc.get("batch_size", 32), num_workers=lc.get("num_workers", 2),
                           crop_size=lc.get("crop_size", 256), shuffle_buffer=lc.get("shuffle_buffer", 1000),
                           epoch_batches=lc.get("epoch_batches") if mode == "train" else None,
                           augment=lc.get("augment", True), seed=int(cfg.get("seed", 0)) + 1000 * stage,
                           flip_left=lc.get("flip_left", True),
                           start_step=start_step))


def _to(batch: dict, device) -> dict:
    return {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}


def _optimizer(net, lr: float, freeze: bool):
    for enc in net.encoders():
        for name, p in enc.named_parameters():
            p.requires_grad_(not freeze and not name.startswith("fc."))
    params = [p for p in net.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=lr)


def evaluate(net, loader, device, max_batches: int | None = None, contact: bool = False) -> dict:
    """Scores of ``model.scoring`` over an evaluation loader (hand error, AUC, Chamfer, and with
    ``contact`` penetration depth and intersection volume)."""
    from model.scoring import predict, score

    return score(predict(net, loader, device, max_batches, contact=contact))


def _plot(log_rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot([r["step"] for r in log_rows], [r["loss"] for r in log_rows])
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.set_yscale("log")
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


def train(cfg: dict, progress: bool = True) -> dict:
    """Run (or resume) a training run; returns the last evaluation and the log."""
    from tqdm import tqdm

    rank, world = _dist()
    device = torch.device(cfg.get("device") or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(int(cfg.get("seed", 0)))
    net = build_model(cfg).to(device)
    stages = cfg.get("stages") or [{"epochs": 400, "lr": 1e-4, "freeze_encoders": False},
                                   {"epochs": 100, "lr": 1e-5, "freeze_encoders": True}]
    state = {"stage": 0, "epoch": 0, "step_in_stage": 0, "step": 0}
    last = out / "last.pt"
    ckpt = None
    if last.is_file():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        net.load_state_dict(ckpt["model"])
        state = ckpt["state"]
    elif cfg.get("init_from"):
        init = torch.load(cfg["init_from"], map_location="cpu", weights_only=False)
        net.load_state_dict(init["model"])
    log_rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()] if ckpt and (out / "log.jsonl").is_file() else []
    log_rows = [r for r in log_rows if r["step"] <= state["step"]]
    if rank == 0:  # steps after the checkpoint are redone: drop them from the log
        (out / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log_rows))
    eval_dirs = cfg.get("eval") or []
    result = {}
    opt = None
    max_steps = cfg.get("max_steps")
    for si in range(state["stage"], len(stages)):
        st = stages[si]
        opt = _optimizer(net, float(st["lr"]), bool(st.get("freeze_encoders")))
        # DDP is built per stage: it registers the parameters that need gradients at wrap time,
        # and freezing the encoders changes that set.
        ddp = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
        if ckpt is not None and si == state["stage"] and ckpt.get("optimizer") is not None:
            opt.load_state_dict(ckpt["optimizer"])
        loader = make_loader(cfg, cfg["train"], "train", stage=si, start_step=state["step_in_stage"])
        for epoch in range(state["epoch"], int(st["epochs"])):
            it = tqdm(loader, desc=f"{cfg.get('name', 'train')} stage {si} epoch {epoch}", disable=not progress or rank,
                      leave=False)
            # After a resume the loader's stream already continues at step_in_stage: run only
            # what is left of this epoch.
            remaining = len(loader) - (state["step_in_stage"] - epoch * len(loader))
            processed = 0
            for bi, batch in enumerate(it):
                if bi >= remaining or (max_steps and state["step"] >= max_steps):
                    break
                processed += 1
                b = _to(batch, device)
                outp = ddp(b["image"])
                loss, terms = total_loss(outp, b, net.cfg)
                opt.zero_grad()
                loss.backward()
                opt.step()
                state["step"] += 1
                state["step_in_stage"] += 1
                row = {"step": state["step"], "stage": si, "epoch": epoch, "loss": float(loss.detach()), **terms,
                       "time": time.time()}
                log_rows.append(row)
                if rank == 0:
                    with open(out / "log.jsonl", "a") as f:
                        f.write(json.dumps(row) + "\n")
                    it.set_postfix(loss=f"{row['loss']:.1f}")
                every = int(cfg.get("checkpoint_every", 0) or 0)
                if rank == 0 and every and state["step"] % every == 0:
                    _save(last, net, opt, state, cfg)
            epoch_complete = processed >= remaining
            if epoch_complete:
                state["epoch"] = epoch + 1
            if rank == 0:
                _save(last, net, opt, state, cfg)
            if epoch_complete and eval_dirs and rank == 0 and (epoch + 1) % int(cfg.get("eval_every", 1)) == 0:
                result = evaluate(net, make_loader(cfg, eval_dirs, "eval"), device, cfg.get("eval_batches"),
                                  contact=bool(cfg.get("eval_contact")))
                with open(out / "eval.jsonl", "a") as f:
                    f.write(json.dumps({"step": state["step"], "stage": si, "epoch": epoch, **result}) + "\n")
            if max_steps and state["step"] >= max_steps:
                break
        if state["epoch"] < int(st["epochs"]):
            break  # cut by max_steps inside this stage: resume continues here
        state = {"stage": si + 1, "epoch": 0, "step_in_stage": 0, "step": state["step"]}
        ckpt = None
    if rank == 0:
        _save(out / "final.pt", net, None, state, cfg)
        _save(last, net, opt, state, cfg)  # with the optimiser: a capped run (max_steps) can go on
        with open(out / "log.csv", "w", newline="") as f:
            keys = sorted({k for r in log_rows for k in r})
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(log_rows)
        _plot(log_rows, out / "loss.png")
    return {"eval": result, "log": log_rows, "state": state}


def _save(path: Path, net, opt, state: dict, cfg: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"model": net.state_dict(), "optimizer": opt.state_dict() if opt is not None else None,
                "state": dict(state), "config": cfg, "model_config": net.cfg.to_dict()}, tmp)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a top-level config value (YAML syntax), e.g. --set max_steps=10")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if not a.config.is_file():
        print(f"model.train: error: --config {a.config}: not found", file=sys.stderr)
        return 2
    cfg = load_config(a.config)
    for kv in a.set:
        k, _, v = kv.partition("=")
        cfg[k] = yaml.safe_load(v)
    res = train(cfg, progress=not a.no_progress)
    first, lastrow = (res["log"][0], res["log"][-1]) if res["log"] else ({}, {})
    print(f"{cfg.get('name', 'train')}: {res['state']['step']} steps, loss {first.get('loss', float('nan')):.1f} -> "
          f"{lastrow.get('loss', float('nan')):.1f}; eval {json.dumps(res['eval'])}; run dir {cfg['out']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
