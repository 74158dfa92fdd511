"""The one way hodata opens a pickle: a restricted unpickler that admits only plain data.

A pickle is a program: ``find_class`` can hand the loader any callable (``os.system``,
``eval``, ...), and the pickle then calls it. The dataset pickles (HO-3D and ObMan meta, MANO
models) hold only dicts, lists, strings, numbers and numpy arrays, so everything else is
refused before it can run. Reference: mano.md §3.

* Allowed always: numpy array/scalar/dtype reconstruction (under both the NumPy 1 module
  ``numpy.core`` and NumPy 2's ``numpy._core``), ``copyreg._reconstructor`` (how protocol 0-1
  pickles rebuild an ndarray), ``_codecs.encode`` for latin-1 only (how Python 3 protocol-2
  pickles store bytes) and the harmless builtins ``set frozenset slice complex object``.
* ``stub_modules``: module prefixes (e.g. ``"chumpy"``) whose classes become inert
  :class:`Stub` records of their pickled state, for callers that resolve them themselves.
* ``extra``: a mapping ``(module, name) -> object`` of further allowed globals.

After loading, the result is walked: anything but plain containers, numbers, strings, bytes,
numeric numpy arrays and stubs is refused as well (no object arrays).
"""

from __future__ import annotations

import codecs
import io
import pickle
from pathlib import Path

import numpy as np


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle asked for something that is not plain data."""


class Stub:
    """An inert stand-in for a class of a stubbed module: keeps the pickled state, runs nothing."""

    module = "?"
    qualname = "?"

    def __init__(self, *args, **kwargs):
        self.args = args
        self.state = None

    def __setstate__(self, state):
        self.state = state

    def __repr__(self):
        return f"<Stub {self.module}.{self.qualname}>"


def _latin1_encode(obj, encoding="latin1", errors="strict"):
    if str(encoding).lower().replace("-", "").replace("_", "") not in ("latin1", "iso88591"):
        raise UnsafePickleError(f"_codecs.encode with codec {encoding!r} is not allowed")
    return codecs.encode(obj, "latin1", errors)


def _numpy_core():
    return getattr(np, "_core", None) or np.core


_ALLOWED_BUILTINS = {"set": set, "frozenset": frozenset, "slice": slice, "complex": complex, "object": object}


def _allowed_global(module: str, name: str):
    if module in ("builtins", "__builtin__") and name in _ALLOWED_BUILTINS:
        return _ALLOWED_BUILTINS[name]
    if module in ("copyreg", "copy_reg") and name == "_reconstructor":
        import copyreg

        return copyreg._reconstructor
    if module == "_codecs" and name == "encode":
        return _latin1_encode
    if module == "numpy" and name in ("dtype", "ndarray"):
        return getattr(np, name)
    for prefix in ("numpy.core.", "numpy._core."):
        if module.startswith(prefix):
            sub = module[len(prefix):]
            core = _numpy_core()
            if sub == "multiarray" and name in ("_reconstruct", "scalar"):
                return getattr(core.multiarray, name)
            if sub == "numeric" and name == "_frombuffer":  # protocol-5 ndarray pickles
                return core.numeric._frombuffer
    return None


class RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, *, source: str = "pickle", stub_modules=(), extra=None, **kwargs):
        super().__init__(file, **kwargs)
        self.source = source
        self.stub_modules = tuple(stub_modules)
        self.extra = dict(extra or {})
        self._stubs: dict[tuple[str, str], type] = {}

    def find_class(self, module, name):
        obj = self.extra.get((module, name))
        if obj is None:
            obj = _allowed_global(module, name)
        if obj is not None:
            return obj
        if any(module == p or module.startswith(p + ".") for p in self.stub_modules):
            k = (module, name)
            if k not in self._stubs:
                self._stubs[k] = type(name, (Stub,), {"module": module, "qualname": name})
            return self._stubs[k]
        raise UnsafePickleError(f"{self.source}: refused to load {module}.{name} (only plain data is allowed)")

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self.source}: refused a persistent id")


_PLAIN = (str, bytes, int, float, bool, complex, type(None), np.generic)


def check_plain(obj, source: str = "pickle", _depth: int = 0) -> None:
    """Raise UnsafePickleError unless ``obj`` is plain data (see the module docstring)."""
    if _depth > 100:
        raise UnsafePickleError(f"{source}: nesting deeper than 100")
    if isinstance(obj, _PLAIN) or isinstance(obj, Stub):
        if isinstance(obj, Stub):
            check_plain(obj.state, source, _depth + 1)
        return
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise UnsafePickleError(f"{source}: object arrays are not allowed")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            check_plain(k, source, _depth + 1)
            check_plain(v, source, _depth + 1)
        return
    if isinstance(obj, (list, tuple, set, frozenset)):
        for v in obj:
            check_plain(v, source, _depth + 1)
        return
    raise UnsafePickleError(f"{source}: holds a {type(obj).__name__}, which is not plain data")


def loads(data: bytes, *, source: str = "pickle", stub_modules=(), extra=None):
    """Unpickle plain data from bytes. Python 2 pickles are read with latin-1, as the datasets need."""
    try:
        obj = RestrictedUnpickler(io.BytesIO(data), source=source, stub_modules=stub_modules, extra=extra,
                                  encoding="latin1").load()
    except UnsafePickleError:
        raise
    except Exception as e:  # noqa: BLE001 - truncated or malformed pickles raise many kinds
        raise pickle.UnpicklingError(f"{source}: not a readable pickle ({type(e).__name__}: {e})") from None
    check_plain(obj, source)
    return obj


def load(path, *, stub_modules=(), extra=None):
    """Unpickle plain data from a file; errors name the file."""
    path = Path(path)
    return loads(path.read_bytes(), source=str(path), stub_modules=stub_modules, extra=extra)
