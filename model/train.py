"""Training from hodata shards: ``python -m hodata.model.train --config FILE`` (YAML).

A run is a list of stages (the paper's schedule: Adam 1e-4 for 400 epochs, then encoders frozen
and 1e-5 for 100); ObMan pretraining and each fine-tuning are runs of their own, a fine-tuning
run starting from the pretrained checkpoint (``init_from``). A run directory holds
``last.pt`` (full resume: model, optimiser, stage, epoch, step and the loader's stream state —
the loader goes on from that place of its pass, with any number of ranks and workers), ``final.pt``, ``log.jsonl``, ``log.csv``, ``loss.png`` and ``eval.jsonl``.
Multi-GPU / multi-node: start it with ``torchrun``; ranks are taken from the environment, every
rank trains on its own stream and evaluates its own block of the evaluation outputs.

Config keys (see ``pipelines/*.yaml``; an unknown key at any level is an error)::

    name, out, seed, device, mano_dir (or $HODATA_MANO_DIR; "synthetic" = the test asset, demos only),
    train: [output dirs], weights, eval: [output dirs], model: {ModelConfig fields},
    loader: {LoaderConfig fields: batch_size, num_workers, crop_size, epoch_batches, sampling, repeat,
             choose, shuffle_buffer, shuffle_block, augment, flip_left, crop_scale, center_jitter, scale_sigma, scale_clip, rotation,
             color_jitter, object_points, pin_memory},
    stages: [{epochs, lr, freeze_encoders}], init_from, backbone_weights, require_backbone_weights,
    freeze_batchnorm, grad_clip, warmup_steps, amp (null | bf16 | fp16), channels_last,
    log_every, eval_every, eval_batches, eval_contact, checkpoint_every (steps), max_steps
"""

from __future__ import annotations

import argparse
import csv
import itertools
import difflib
import json
import os
import sys
import time
import warnings
from dataclasses import fields
from pathlib import Path

import torch
import yaml

from hodata.errors import UsageError

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import ModelConfig
from .losses import total_loss
from .network import CollaborativeNet

TOP_KEYS = {"name", "out", "seed", "device", "mano_dir", "train", "weights", "eval", "model", "loader", "stages",
            "init_from", "backbone_weights", "require_backbone_weights", "freeze_batchnorm", "grad_clip",
            "warmup_steps", "amp", "channels_last", "log_every", "eval_every", "eval_batches", "eval_contact",
            "checkpoint_every", "max_steps", "allow_other_backbone_weights", "bn_recalibration_batches"}
STAGE_KEYS = {"epochs", "lr", "freeze_encoders"}
# LoaderConfig fields a config may set (the rest are decided by the trainer).
LOADER_KEYS = {"batch_size", "num_workers", "crop_size", "epoch_batches", "sampling", "repeat", "choose",
               "shuffle_buffer", "shuffle_block", "augment", "flip_left",
               "crop_scale", "center_jitter", "scale_sigma", "scale_clip", "rotation", "color_jitter",
               "object_points", "pin_memory", "reduced_decode", "region_decode", "device_decode"}
AMP_DTYPES = {None: None, "bf16": torch.bfloat16, "fp16": torch.float16}


class ConfigError(SystemExit):
    """A config mistake: one line, exit status 2."""

    def __init__(self, msg: str):
        super().__init__(2)
        self.msg = msg

    def __str__(self):
        return self.msg


def _check_keys(d: dict, allowed: set, where: str) -> None:
    for k in d:
        if k not in allowed:
            close = difflib.get_close_matches(str(k), sorted(allowed), n=1, cutoff=0.5)
            raise ConfigError(f"config {where}{k}: unknown key" + (f" (did you mean {close[0]!r}?)" if close else ""))


# The type of every top-level and stage key (dataclass-annotation syntax, see config.check_value).
TOP_TYPES = {"name": "str", "out": "str", "seed": "int", "device": "str | None", "mano_dir": "str | None",
             "train": "list", "weights": "list | None", "eval": "list | None", "model": "dict | None",
             "loader": "dict | None", "stages": "list | None", "init_from": "str | None",
             "backbone_weights": "str | None", "require_backbone_weights": "bool", "freeze_batchnorm": "bool",
             "grad_clip": "float | None", "warmup_steps": "int | None", "amp": "str | None", "channels_last": "bool",
             "log_every": "int", "eval_every": "int", "eval_batches": "int | None", "eval_contact": "bool",
             "checkpoint_every": "int | None", "max_steps": "int | None", "allow_other_backbone_weights": "bool",
             "bn_recalibration_batches": "int"}
STAGE_TYPES = {"epochs": "int", "lr": "float", "freeze_encoders": "bool"}
REQUIRED = ("out", "train")


def check_config(cfg: dict) -> dict:
    """Refuse unknown keys at every level (a misspelt key would otherwise be ignored), missing
    required keys, values of the wrong type and words outside a field's choices — each with one
    line naming the key."""
    from hodata.stream import LoaderConfig

    from .config import check_value

    if not isinstance(cfg, dict):
        raise ConfigError("config: not a YAML mapping")
    _check_keys(cfg, TOP_KEYS, "")
    loader_types = {f.name: f.type for f in fields(LoaderConfig)}
    try:
        for k, v in cfg.items():
            check_value(v, TOP_TYPES[k], f"config {k}")
        for d in cfg.get("train") or []:
            check_value(d, "str", "config train[]")
        _check_keys(cfg.get("loader") or {}, LOADER_KEYS, "loader.")
        for k, v in (cfg.get("loader") or {}).items():
            check_value(v, loader_types[k], f"config loader.{k}")
        _check_keys(cfg.get("model") or {}, {f.name for f in fields(ModelConfig)}, "model.")
        ModelConfig.from_dict(cfg.get("model"))  # types and choices
        for i, st in enumerate(cfg.get("stages") or []):
            if not isinstance(st, dict) or "epochs" not in st or "lr" not in st:
                raise ConfigError(f"config stages[{i}]: needs epochs and lr")
            _check_keys(st, STAGE_KEYS, f"stages[{i}].")
            for k, v in st.items():
                check_value(v, STAGE_TYPES[k], f"config stages[{i}].{k}")
    except ValueError as e:
        raise ConfigError(str(e).replace("model.", "config model.", 1) if str(e).startswith("model.") else str(e)) from None
    if cfg.get("device") is not None:
        try:
            torch.device(cfg["device"])
        except RuntimeError:
            raise ConfigError(f"config device {cfg['device']!r}: not a torch device (cpu, cuda, cuda:1, mps ...)") from None
    if cfg.get("amp") not in AMP_DTYPES:
        raise ConfigError(f"config amp {cfg.get('amp')!r}: expected null, bf16 or fp16")
    for k in REQUIRED:
        if k not in cfg:
            raise ConfigError(f"config {k}: required (the run folder and the training outputs; --set {k}=...)")
    return cfg


def read_yaml_config(path, text: str | None = None) -> dict:
    """A config file's mapping through hodata's one YAML reader (no aliases, bounded size)."""
    from hodata import plainyaml

    try:
        return plainyaml.loads(Path(path).read_text() if text is None else text, str(path))
    except plainyaml.YamlRefused as e:
        raise ConfigError(str(e)) from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None


def load_config(path) -> dict:
    return check_config(read_yaml_config(path))


def mano_model(cfg: dict):
    """The right-hand MANO model: the user's files, or — only when asked for — the synthetic asset."""
    from hodata import mano

    if cfg.get("mano_dir") == "synthetic":
        from hodata.synthetic import synthetic_mano_model

        return synthetic_mano_model()
    return mano.load_models(cfg.get("mano_dir"))["right"]  # None: $HODATA_MANO_DIR


def build_model(cfg: dict) -> CollaborativeNet:
    try:
        mcfg = ModelConfig.from_dict({"image_size": (cfg.get("loader") or {}).get("crop_size", 256),
                                      **(cfg.get("model") or {})})
    except ValueError as e:
        raise ConfigError(f"config {e}") from None
    net = CollaborativeNet(mano_model(cfg), mcfg)
    bw = cfg.get("backbone_weights")
    if bw:
        from .resnet import load_backbone_weights

        if not Path(bw).is_file():
            raise ConfigError(f"backbone_weights {bw}: not found (torchvision's ImageNet resnet18-f37072fd.pth)")
        from .resnet import BackboneWeightsError

        try:
            for enc in net.encoders():
                load_backbone_weights(enc, bw, allow_other=bool(cfg.get("allow_other_backbone_weights")))
        except BackboneWeightsError as e:
            raise ConfigError(f"backbone_weights {e}") from None
    elif not cfg.get("init_from"):
        if cfg.get("require_backbone_weights"):
            raise ConfigError("this config trains on real data and needs ImageNet weights: set backbone_weights to "
                              "torchvision's resnet18-f37072fd.pth (recipes: --set RESNET18=/path/resnet18-f37072fd.pth)")
        warnings.warn("no backbone_weights (ImageNet resnet18-f37072fd.pth): ResNet-18 encoders start from random "
                      "initialisation", stacklevel=2)
    return net


def rank_world() -> tuple[int, int]:
    """(rank, world size), starting the process group when torchrun asked for several ranks."""
    from hodata import ranks

    ranks.start_from_env()
    return ranks.rank_world()


def default_device() -> torch.device:
    if not torch.cuda.is_available():
        return torch.device("cpu")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return torch.device("cuda")


def make_loader(cfg: dict, dirs, mode: str, stage: int = 0, start_step: int = 0, pin_memory: bool = False,
                resume_state: dict | None = None):
    from hodata.stream import LoaderConfig, make_loader as mk

    lc = {k: v for k, v in (cfg.get("loader") or {}).items() if k in LOADER_KEYS}
    if "scale_clip" in lc:
        lc["scale_clip"] = tuple(lc["scale_clip"])
    if "color_jitter" in lc and lc["color_jitter"]:
        lc["color_jitter"] = tuple(lc["color_jitter"])
    lc.setdefault("pin_memory", pin_memory)
    if mode != "train":
        lc.pop("epoch_batches", None)
    return mk(LoaderConfig(dirs=list(dirs), mode=mode, weights=cfg.get("weights") if mode == "train" else None,
                           seed=int(cfg.get("seed", 0)) + 1000 * stage, start_step=start_step,
                           resume_state=resume_state if mode == "train" else None, **lc))


def _optimizer(net, lr: float, freeze: bool):
    for enc in net.encoders():
        for name, p in enc.named_parameters():
            p.requires_grad_(not freeze and not name.startswith("fc."))
    params = [p for p in net.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=lr)


def set_train_mode(net, freeze_encoders: bool, freeze_batchnorm: bool) -> None:
    """Training mode, except that frozen encoders run in eval mode (their BatchNorm neither
    updates running statistics nor normalises by batch statistics), and with
    ``freeze_batchnorm`` every BatchNorm layer does (obman_train's ``--freeze_batchnorm``)."""
    net.train()
    if freeze_encoders:
        for enc in net.encoders():
            enc.eval()
    if freeze_batchnorm:
        for m in net.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()


def recalibrate_batchnorm(net, batches, device, freeze_encoders: bool = False, freeze_batchnorm: bool = False,
                          autocast_dtype=None) -> int:
    """Replace the running statistics of every BatchNorm layer that trains by their exact
    average over ``batches`` (forward passes in training mode, no gradients; "precise BN"): the
    running mean becomes the mean of the batch means and the running variance the mean of the
    **biased** batch variances — the ones training normalised with.

    Why: in eval mode BatchNorm uses running averages with momentum 0.1, i.e. mostly the last
    ~10 steps' batch statistics, computed while the weights were moving; at the small batches
    and high learning rates of short runs they lag the final weights far enough to make
    eval-mode losses 10-100x the training ones. Why biased: PyTorch keeps the unbiased variance,
    N/(N-1) times what a training step divides by, with N the values per channel in a batch —
    only 16 in ResNet-18's last stage at 64 px and batch 4 (2 x 2 positions), where that factor
    of 1.07 alone made a fitted network's eval-mode Chamfer 40x its train-mode one. With the
    biased variance, eval mode on the recalibration batch computes what train mode computes.
    Recalibrating at the end of each stage and before each evaluation makes eval mode score the
    network that was trained. Layers that are frozen (``freeze_encoders`` /
    ``freeze_batchnorm``) keep their statistics. Returns the number of batches used."""
    from hodata.stream import to_device

    layers = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if freeze_batchnorm or not layers:
        return 0
    frozen = {id(m) for enc in net.encoders() for m in enc.modules()} if freeze_encoders else set()
    layers = [m for m in layers if id(m) not in frozen]
    # per layer: calls, sum of batch means, sum of biased batch variances. Calls, not batches: a
    # layer can run more than once a forward pass (the object decoder runs in every iteration
    # of the exchange), and each call is one batch of its statistics, as in PyTorch's own average.
    sums = {id(m): [0, 0.0, 0.0] for m in layers}

    def record(m, inputs):
        x = inputs[0].detach().float()
        dims = [d for d in range(x.dim()) if d != 1]
        var, mean = torch.var_mean(x, dim=dims, unbiased=False)
        acc = sums[id(m)]
        acc[0], acc[1], acc[2] = acc[0] + 1, acc[1] + mean, acc[2] + var

    hooks = [m.register_forward_pre_hook(record) for m in layers]
    was_training = net.training
    set_train_mode(net, freeze_encoders, False)
    n = 0
    try:
        with torch.no_grad():
            for b in batches:
                b = to_device(b, device)
                with torch.autocast(torch.device(device).type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
                    net(b["image"])
                n += 1
    finally:
        for h in hooks:
            h.remove()
        net.train(was_training)
    with torch.no_grad():
        for m in layers:
            calls, mean, var = sums[id(m)]
            if calls:
                m.running_mean.copy_(mean / calls)
                m.running_var.copy_(var / calls)
                m.num_batches_tracked.fill_(calls)
    return n


def _recalibrate(net, cfg: dict, stage: int, step: int, device, frozen: bool, freeze_bn: bool, amp_dtype) -> None:
    """recalibrate_batchnorm over ``bn_recalibration_batches`` batches (default 20; 0 = off) of a
    training stream of its own, seeded by the step, so a resumed run recalibrates identically."""
    n = int(cfg.get("bn_recalibration_batches", 20) or 0)
    if n <= 0 or not cfg.get("train"):
        return
    c = dict(cfg, seed=int(cfg.get("seed", 0)) + 7919 + step)
    loader = make_loader(c, cfg["train"], "train", stage=stage)
    recalibrate_batchnorm(net, itertools.islice(loader, n), device, frozen, freeze_bn, amp_dtype)


def evaluate(net, loader, device, max_batches: int | None = None, contact: bool = False, autocast_dtype=None) -> dict:
    """Scores of ``model.scoring`` over an evaluation loader (every rank predicts its block; the
    scores cover every sample once)."""
    from .scoring import predict, score

    return score(predict(net, loader, device, max_batches, contact=contact, autocast_dtype=autocast_dtype))


LOSS_UNITS = {"loss": "weighted sum", "reconstruction": "mm², hand + object", "hand_joints": "mm²", "hand_verts": "mm²", "object": "mm² (Chamfer)",
              "earlier_iterations": "mm², the estimates before the final ones (iteration_loss_weight)",
              "asso": "unitless, before its weight"}


def _progress_terms(row: dict) -> str:
    """The terms a progress line shows: the reconstruction loss in mm² (hand and object apart)
    and L_asso unweighted — not the weighted sum, which the balanced L_asso weight dominates."""
    hand = row.get("hand_joints", 0.0) + row.get("hand_verts", 0.0)
    text = f"loss {row.get('reconstruction', row['loss']):.1f} mm² (hand {hand:.1f}, object {row.get('object', 0.0):.1f})"
    if "asso" in row:
        text += f", L_asso {row['asso']:.3f}"
    return text


def _plot(log_rows: list[dict], eval_rows: list[dict], path: Path) -> None:
    """Each loss term (log scale, with units), the evaluation hand error and object Chamfer, and
    the stage boundaries."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    if not log_rows:
        return
    fig, axes = plt.subplots(1, 2 if eval_rows else 1, figsize=(11 if eval_rows else 6, 3.6), squeeze=False)
    ax = axes[0, 0]
    steps = [r["step"] for r in log_rows]
    for k, unit in LOSS_UNITS.items():
        vals = [r.get(k) for r in log_rows]
        if any(v is not None and v > 0 for v in vals):
            ax.plot(steps, [v if v is not None and v > 0 else float("nan") for v in vals], label=f"{k} [{unit}]",
                    lw=1.2 if k == "loss" else 0.9)
    bounds = [a["step"] + 0.5 for a, r in zip(log_rows, log_rows[1:]) if r["stage"] != a["stage"]]
    for ax_ in axes[0]:
        for b in bounds:
            ax_.axvline(b, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("training loss (log)")
    ax.set_yscale("log")
    ax.set_title("training loss per term; dashed: stage boundary", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    if eval_rows:
        ax2 = axes[0, 1]
        es = [r["step"] for r in eval_rows]
        if any("hand_error_mm" in r for r in eval_rows):
            ax2.plot(es, [r.get("hand_error_mm", float("nan")) for r in eval_rows], "o-", label="hand error [mm]")
        ax2.set_xlabel("optimiser step")
        ax2.set_ylabel("hand error (mm)")
        if any("object_chamfer_mm2" in r for r in eval_rows):
            ax3 = ax2.twinx()
            ax3.plot(es, [r.get("object_chamfer_mm2", float("nan")) for r in eval_rows], "s-", color="C1",
                     label="object Chamfer [mm²]")
            ax3.set_ylabel("object Chamfer (mm²)")
            ax3.legend(fontsize=7, loc="lower left")
        ax2.legend(fontsize=7, loc="upper right")
        ax2.set_title("evaluation (eval mode)", fontsize=9)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


def train(cfg: dict, progress: bool = True) -> dict:
    """Run (or resume) a training run; returns the last evaluation and the log."""
    from tqdm import tqdm

    from hodata.stream import to_device

    check_config(cfg)
    rank, world = rank_world()
    device = torch.device(cfg.get("device") or default_device())
    cuda = device.type == "cuda"
    amp_dtype = AMP_DTYPES[cfg.get("amp")]
    channels_last = bool(cfg.get("channels_last"))
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(int(cfg.get("seed", 0)))
    net = build_model(cfg).to(device)
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
    stages = cfg.get("stages") or [{"epochs": 400, "lr": 1e-4, "freeze_encoders": False},
                                   {"epochs": 100, "lr": 1e-5, "freeze_encoders": True}]
    state = {"stage": 0, "epoch": 0, "step_in_stage": 0, "step": 0}
    last = out / "last.pt"
    ckpt = None
    if last.is_file():
        ckpt = load_checkpoint(last)
        net.load_state_dict(ckpt["model"])
        state = ckpt["state"]
    elif cfg.get("init_from"):
        net.load_state_dict(load_checkpoint(cfg["init_from"])["model"])
    log_rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()] if ckpt and (out / "log.jsonl").is_file() else []
    log_rows = [r for r in log_rows if r["step"] <= state["step"]]
    eval_rows = [json.loads(x) for x in (out / "eval.jsonl").read_text().splitlines()] if ckpt and (out / "eval.jsonl").is_file() else []
    eval_rows = [r for r in eval_rows if r["step"] <= state["step"]]
    if rank == 0:  # steps after the checkpoint are redone: drop them from the logs
        (out / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log_rows))
        (out / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in eval_rows))
    eval_dirs = cfg.get("eval") or []
    result = {}
    opt = None
    max_steps = cfg.get("max_steps")
    log_every = max(1, int(cfg.get("log_every", 10)))
    grad_clip = cfg.get("grad_clip")
    warmup = int(cfg.get("warmup_steps", 0) or 0)
    scaler = torch.amp.GradScaler("cuda", enabled=cuda and amp_dtype == torch.float16)
    freeze_bn = bool(cfg.get("freeze_batchnorm"))
    recalibrated_at = None
    for si in range(state["stage"], len(stages)):
        st = stages[si]
        frozen = bool(st.get("freeze_encoders"))
        base_lr = float(st["lr"])
        opt = _optimizer(net, base_lr, frozen)
        # DDP is built per stage: it registers the parameters that need gradients at wrap time,
        # and freezing the encoders changes that set.
        ddp = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
        if ckpt is not None and si == state["stage"] and ckpt.get("optimizer") is not None:
            opt.load_state_dict(ckpt["optimizer"])
        # After a resume the loader goes on from its saved state (any world size and workers),
        # or — a checkpoint from before the state was saved — from step_in_stage.
        loader = make_loader(cfg, cfg["train"], "train", stage=si, start_step=state["step_in_stage"], pin_memory=cuda,
                             resume_state=state.get("loader"))
        for epoch in range(state["epoch"], int(st["epochs"])):
            set_train_mode(net, frozen, freeze_bn)
            # what is left of this epoch (all of it, but after a resume); no batch is fetched
            # that is not trained on, so the loader's state is always that of the last step
            remaining = len(loader)
            it = tqdm(total=remaining, desc=f"{cfg.get('name', 'train')} stage {si} epoch {epoch}",
                      disable=not progress or rank, leave=False)
            batches = iter(loader)
            processed = 0
            window = {"t0": time.perf_counter(), "wait": 0.0, "samples": 0}
            t_fetch = time.perf_counter()
            for bi in range(remaining):
                if max_steps and state["step"] >= max_steps:
                    break
                batch = next(batches)
                it.update(1)
                window["wait"] += time.perf_counter() - t_fetch
                processed += 1
                b = to_device(batch, device, channels_last)
                window["samples"] += len(batch["key"]) * world
                if warmup:  # linear warm-up over the run's first steps, then the stage's rate
                    for g in opt.param_groups:
                        g["lr"] = base_lr * min(1.0, (state["step"] + 1) / warmup)
                with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                    outp = ddp(b["image"])
                loss, terms = total_loss(outp, b, net.cfg)
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                if grad_clip:
                    scaler.unscale_(opt)
                    torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], float(grad_clip))
                scaler.step(opt)
                scaler.update()
                state["step"] += 1
                state["step_in_stage"] += 1
                if state["step"] % log_every == 0 or bi + 1 >= remaining:
                    # The only host synchronisation of a step: reading the loss values.
                    elapsed = time.perf_counter() - window["t0"]
                    row = {"step": state["step"], "stage": si, "epoch": epoch, "loss": float(loss.detach()),
                           **{k: float(v) for k, v in terms.items()}, "lr": opt.param_groups[0]["lr"],
                           "samples_per_s": window["samples"] / max(elapsed, 1e-9),
                           "data_wait_share": window["wait"] / max(elapsed, 1e-9), "time": time.time()}
                    if cuda:
                        row["peak_gpu_mem_mb"] = torch.cuda.max_memory_allocated(device) / 2 ** 20
                    window = {"t0": time.perf_counter(), "wait": 0.0, "samples": 0}
                    log_rows.append(row)
                    if rank == 0:
                        with open(out / "log.jsonl", "a") as f:
                            f.write(json.dumps(row) + "\n")
                        shown = _progress_terms(row)
                        it.set_postfix_str(shown)
                        if not progress:  # no bar: a plain line per logged step, so a run is never silent
                            print(f"{cfg.get('name', 'train')}: step {state['step']} (stage {si}, epoch {epoch}) "
                                  f"{shown}, {row['samples_per_s']:.1f} samples/s", flush=True)
                state["loader"] = loader.state_dict()
                every = int(cfg.get("checkpoint_every", 0) or 0)
                if rank == 0 and every and state["step"] % every == 0:
                    save_checkpoint(last, net, opt, state, cfg)
                t_fetch = time.perf_counter()
            batches.close()
            it.close()
            epoch_complete = processed >= remaining
            if epoch_complete:
                state["epoch"] = epoch + 1
            do_eval = epoch_complete and eval_dirs and (epoch + 1) % int(cfg.get("eval_every", 1)) == 0
            if do_eval:  # before the checkpoint, so a resumed run has the same statistics
                _recalibrate(net, cfg, si, state["step"], device, frozen, freeze_bn, amp_dtype)
                recalibrated_at = state["step"]
            # A run cut inside the epoch (max_steps) saves last.pt once, at its end, after the final
            # recalibration: not here as well (a checkpoint is 0.3-0.9 GB)
            if rank == 0 and epoch_complete:
                save_checkpoint(last, net, opt, state, cfg)
            if do_eval:
                result = evaluate(net, make_loader(cfg, eval_dirs, "eval", pin_memory=cuda), device,
                                  cfg.get("eval_batches"), contact=bool(cfg.get("eval_contact")), autocast_dtype=amp_dtype)
                result.pop("hand_pck_curve", None)
                row = {"step": state["step"], "stage": si, "epoch": epoch, **result}
                eval_rows.append(row)
                if rank == 0:
                    with open(out / "eval.jsonl", "a") as f:
                        f.write(json.dumps(row) + "\n")
            if max_steps and state["step"] >= max_steps:
                break
        if state["epoch"] < int(st["epochs"]):
            break  # cut by max_steps inside this stage: resume continues here
        state = {"stage": si + 1, "epoch": 0, "step_in_stage": 0, "step": state["step"]}
        ckpt = None
    if recalibrated_at != state["step"]:
        # the final network's statistics, from its own weights (skipped when the last evaluation
        # just did it at this step)
        last_stage = min(state["stage"], len(stages) - 1)
        _recalibrate(net, cfg, last_stage, state["step"], device, bool(stages[last_stage].get("freeze_encoders")),
                     freeze_bn, amp_dtype)
    if rank == 0:
        save_checkpoint(out / "final.pt", net, None, state, cfg)
        save_checkpoint(last, net, opt, state, cfg)  # with the optimiser: a capped run (max_steps) can go on
        with open(out / "log.csv", "w", newline="") as f:
            keys = sorted({k for r in log_rows for k in r})
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(log_rows)
        _plot(log_rows, eval_rows, out / "loss.png")
    return {"eval": result, "log": log_rows, "state": state}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hodata.model.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a top-level config value (YAML syntax), e.g. --set max_steps=10")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if not a.config.is_file():
        print(f"hodata.model.train: error: --config {a.config}: not found", file=sys.stderr)
        return 2
    try:
        cfg = read_yaml_config(a.config)
        if not isinstance(cfg, dict):
            raise ConfigError(f"{a.config}: not a YAML mapping")
        for kv in a.set:
            k, _, v = kv.partition("=")
            cfg[k] = read_yaml_config(f"--set {k}", v)
        res = train(check_config(cfg), progress=not a.no_progress)
    except (ConfigError, UsageError, CheckpointError) as e:  # the user's to fix: one line, exit 2
        print(f"hodata.model.train: error: {e}", file=sys.stderr)
        return 2
    first, lastrow = (res["log"][0], res["log"][-1]) if res["log"] else ({}, {})
    from .evaluate import rounded

    print(f"{cfg.get('name', 'train')}: {res['state']['step']} steps, loss {first.get('loss', float('nan')):.1f} -> "
          f"{lastrow.get('loss', float('nan')):.1f}; eval {json.dumps(rounded(res['eval']))}; run dir {cfg['out']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
