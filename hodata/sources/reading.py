"""File-reading helpers shared by the dataset sources: every failure becomes a SampleError
whose reason names the file, so the sample is rejected and the run goes on."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from hodata import safe_pickle
from hodata.errors import SampleError


def read_image(path: Path, what: str = "image") -> bytes:
    """The file's bytes (passed through unchanged into the shard)."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise SampleError(f"missing {what} {path}") from None
    except OSError as e:
        raise SampleError(f"unreadable {what} {path} ({e})") from None


def load_pickle_dict(path: Path) -> dict:
    """A meta pickle through the restricted unpickler; it must hold a dict."""
    try:
        meta = safe_pickle.load(path)
    except FileNotFoundError:
        raise SampleError(f"missing {path}") from None
    except safe_pickle.UnsafePickleError as e:
        raise SampleError(f"unsafe pickle refused: {e}") from None
    except (pickle.UnpicklingError, OSError) as e:
        raise SampleError(f"corrupt meta pickle: {e}") from None
    if not isinstance(meta, dict):
        raise SampleError(f"{path}: not a dict but {type(meta).__name__}")
    return meta


def checked_array(mapping: dict, key: str, shapes, where) -> np.ndarray:
    """``mapping[key]`` as float64 with one of ``shapes`` and only finite values."""
    shapes = [tuple(s) for s in ([shapes] if isinstance(shapes[0], int) else shapes)]
    try:
        a = np.asarray(mapping[key], dtype=np.float64)
    except KeyError:
        raise SampleError(f"{where}: key {key!r} missing") from None
    except (TypeError, ValueError):
        raise SampleError(f"{where}: {key} is not numeric") from None
    if a.shape not in shapes:
        raise SampleError(f"{where}: {key} has shape {a.shape}, expected {' or '.join(map(str, shapes))}")
    if not np.isfinite(a).all():
        raise SampleError(f"{where}: {key} contains NaN/inf")
    return a
