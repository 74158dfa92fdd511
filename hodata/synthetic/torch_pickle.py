"""Write pickles of torch tensors without torch, in the format ``pickle.dump`` of a dict of CPU
tensors has (OakInk's ``general_info`` files: the same globals, arguments and storage blobs; not
the same bytes, as no memo is written), so the generated trees carry the real format and the
generator needs no torch.

A tensor pickles as ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride,
requires_grad, OrderedDict())``; its storage as ``torch.storage._load_from_bytes(blob)``, where
``blob`` is a legacy-format ``torch.save`` of the storage: the magic number, the protocol (1001)
and the system info, each a pickle; the storage, pickled as the persistent id
``("storage", torch.<Type>Storage, key, "cpu", numel, None)``; the sorted key list; then per
key an int64 element count and the raw little-endian elements. The pickle opcodes are emitted
here directly (``pickle`` itself would import torch to check the globals it names).
tests/test_oakink.py checks that torch reads these files back to the same tensors.
"""

from __future__ import annotations

import pickle
import struct

import numpy as np

_STORAGE_OF = {np.dtype("<f4"): "FloatStorage", np.dtype("<f8"): "DoubleStorage", np.dtype("<i8"): "LongStorage",
               np.dtype("<i4"): "IntStorage", np.dtype("|u1"): "ByteStorage", np.dtype("|b1"): "BoolStorage"}
MAGIC, PROTOCOL = 0x1950a86a20f9469cfc6c, 1001
SYS_INFO = {"protocol_version": PROTOCOL, "little_endian": True, "type_sizes": {"short": 2, "int": 4, "long": 4}}


class Tensor:
    """A numpy array to be pickled as a torch tensor."""

    def __init__(self, array):
        a = np.ascontiguousarray(array)
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)  # torch's storages are little-endian
        if a.dtype not in _STORAGE_OF:
            raise TypeError(f"no torch storage for {a.dtype}")
        self.array = a


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _str(s: str) -> bytes:
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _int(n: int) -> bytes:
    return b"J" + struct.pack("<i", n)


def _storage_blob(a: np.ndarray) -> bytes:
    store = _STORAGE_OF[a.dtype]
    pid = b"(" + _str("storage") + _global("torch", store) + _str("0") + _str("cpu") + _int(a.size) + b"N" + b"t"
    storage = b"\x80\x02" + pid + b"Q" + b"."
    return (pickle.dumps(MAGIC, protocol=2) + pickle.dumps(PROTOCOL, protocol=2) + pickle.dumps(SYS_INFO, protocol=2)
            + storage + pickle.dumps(["0"], protocol=2) + struct.pack("<q", a.size) + a.tobytes())


def _tensor(t: Tensor) -> bytes:
    a = t.array
    blob = _storage_blob(a.reshape(-1))
    storage = _global("torch.storage", "_load_from_bytes") + b"(" + b"B" + struct.pack("<I", len(blob)) + blob + b"tR"
    strides = [int(s // a.itemsize) for s in a.strides] if a.ndim else []
    tup = lambda xs: b"(" + b"".join(_int(x) for x in xs) + b"t"  # noqa: E731
    return (_global("torch._utils", "_rebuild_tensor_v2") + b"(" + storage + _int(0) + tup(a.shape) + tup(strides)
            + b"\x89" + _global("collections", "OrderedDict") + b")R" + b"tR")


def _value(x) -> bytes:
    if isinstance(x, Tensor):
        return _tensor(x)
    if isinstance(x, dict):
        return b"}(" + b"".join(_value(k) + _value(v) for k, v in x.items()) + b"u"
    if isinstance(x, str):
        return _str(x)
    if isinstance(x, (bool, np.bool_)):
        return b"\x88" if x else b"\x89"
    if isinstance(x, (int, np.integer)):
        return _int(int(x))
    if isinstance(x, (float, np.floating)):
        return b"G" + struct.pack(">d", float(x))
    if isinstance(x, np.ndarray):  # a plain numpy array inside: numpy's own pickle of it, unframed
        inner = pickle.dumps(x, protocol=2)
        return inner[2:-1]  # without PROTO and STOP
    raise TypeError(f"cannot write {type(x).__name__}")


def dumps(obj) -> bytes:
    """Pickle bytes of ``obj`` (dicts, strings, numbers, numpy arrays and ``Tensor``s)."""
    return b"\x80\x02" + _value(obj) + b"."
