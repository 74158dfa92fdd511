"""File-reading helpers shared by the dataset sources: every failure becomes a SampleError
whose reason names the file, so the sample is rejected and the run goes on."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import yaml

from hodata import images, plainyaml, safe_pickle
from hodata.errors import SampleError
from hodata.files import read_regular_file


MAX_FILE_BYTES = 256 << 20  # no image or annotation file of these datasets comes near this
_SUFFIX_FORMAT = {".jpg": "jpg", ".jpeg": "jpg", ".png": "png"}


def read_file(path: Path, what: str = "file") -> bytes:
    """A regular file's bytes. A FIFO, a device (a link to /dev/zero) or a file over
    ``MAX_FILE_BYTES`` is refused before reading, so it can neither block nor exhaust memory."""
    try:
        return read_regular_file(path, MAX_FILE_BYTES)
    except ValueError as e:
        raise SampleError(f"{what} {e}") from None
    except FileNotFoundError:
        raise SampleError(f"missing {what} {path}") from None
    except OSError as e:
        raise SampleError(f"unreadable {what} {path} ({e})") from None


def read_image(path: Path, what: str = "image") -> bytes:
    """The file's bytes (passed through unchanged into the shard), checked to be what its name
    says (JPEG bytes in a .jpg, PNG in a .png: an output keeps one image extension) and to
    decode (``images.check_decodes``)."""
    data = read_file(path, what)
    want = _SUFFIX_FORMAT.get(Path(path).suffix.lower())
    got = images.probe(data)[0]  # empty, unknown and truncated files first: their reasons are precise
    if want and got != want:
        raise SampleError(f"{what} {path} holds {got.upper()} data, not the {want.upper()} its name says")
    images.check_decodes(data)
    return data


def load_pickle_value(path: Path, torch_tensors: bool = False):
    """What an annotation pickle holds, through the restricted unpickler (``torch_tensors``:
    tensors become numpy arrays, without torch); SampleError naming the file otherwise."""
    try:
        return safe_pickle.load(path, torch_tensors=torch_tensors)
    except FileNotFoundError:
        raise SampleError(f"missing {path}") from None
    except safe_pickle.UnsafePickleError as e:
        raise SampleError(f"unsafe pickle refused: {e}") from None
    except (pickle.UnpicklingError, OSError) as e:
        raise SampleError(f"corrupt meta pickle: {e}") from None


def load_pickle_dict(path: Path, torch_tensors: bool = False) -> dict:
    """A meta pickle through the restricted unpickler; it must hold a dict."""
    meta = load_pickle_value(path, torch_tensors)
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


def read_yaml(path: Path) -> dict:
    """A YAML mapping (safe loader: plain data only) from a regular file."""
    try:
        data = plainyaml.loads(read_regular_file(path, MAX_FILE_BYTES), str(path))
    except FileNotFoundError:
        raise SampleError(f"missing {path}") from None
    except ValueError as e:  # not a regular file, or too large
        raise SampleError(str(e)) from None
    except (OSError, yaml.YAMLError) as e:
        raise SampleError(f"unreadable {path} ({type(e).__name__})") from None
    if not isinstance(data, dict):
        raise SampleError(f"{path} is not a YAML mapping")
    return data
