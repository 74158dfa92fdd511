"""Checkpoints: plain tensors and plain config values only, loaded with ``weights_only=True``
(a ``.pt`` file is a pickle: loading one any other way lets the file run code)."""

from __future__ import annotations

import os
from pathlib import Path

import torch


class CheckpointError(SystemExit):
    pass


def load_checkpoint(path) -> dict:
    path = Path(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path}: not found") from None
    except Exception as e:  # noqa: BLE001 - UnpicklingError for anything but plain data
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path}: refused (not plain tensors and config: {first})") from None
    if not isinstance(ck, dict) or "model" not in ck:
        raise CheckpointError(f"checkpoint {path}: not a hodata.model.train checkpoint (no 'model' entry)")
    return ck


def save_checkpoint(path: Path, net, opt, state: dict, cfg: dict) -> None:
    """Atomic: written to a temporary name, then renamed."""
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"model": net.state_dict(), "optimizer": opt.state_dict() if opt is not None else None,
                "state": dict(state), "config": cfg, "model_config": net.cfg.to_dict()}, tmp)
    os.replace(tmp, path)
