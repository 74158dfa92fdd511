"""The one way hodata opens a pickle: a restricted unpickler that admits only plain data.

A pickle is a program: ``find_class`` can hand the loader any callable (``os.system``,
``eval``, ...), and the pickle then calls it. The dataset pickles (HO-3D and ObMan meta, MANO
models) hold only dicts, lists, strings, numbers and numpy arrays, so everything else is
refused before it can run.

* Allowed always: numpy array/scalar/dtype reconstruction (under both the NumPy 1 module
  ``numpy.core`` and NumPy 2's ``numpy._core``) from the pickle's own bytes — ``numpy.ndarray``
  resolves to a token only ``_reconstruct`` accepts, with the empty placeholder shape, so a
  pickle can neither allocate an array it holds no data for nor make a strided view;
  ``copyreg._reconstructor`` for stubbed classes only (how protocol 0-1 pickles rebuild class
  instances), ``_codecs.encode`` for latin-1 only (how Python 3 protocol-2 pickles store bytes)
  and the harmless builtins ``set frozenset slice complex object``.
* ``stub_modules``: module prefixes (e.g. ``"chumpy"``) whose classes become inert
  :class:`Stub` records of their pickled state, for callers that resolve them themselves.
* ``extra``: a mapping ``(module, name) -> object`` of further allowed globals.
* ``torch_tensors=True``: tensors pickled by torch with plain ``pickle.dump`` (OakInk's
  ``general_info``) come back as numpy arrays **without importing torch**: exactly three more
  globals are admitted — ``torch._utils._rebuild_tensor_v2``, ``torch.storage._load_from_bytes``
  and ``collections.OrderedDict`` (its hooks) — implemented here. The storage's bytes are a
  legacy ``torch.save`` blob (magic number, protocol 1001, system info, the storage as a
  persistent id naming ``torch.<Type>Storage``, its key list, then per key an int64 element count
  and the raw little-endian elements), read by a second restricted unpickler; an array is built
  only from elements present in the blob, C-contiguous, within the same element budgets.

Every numpy dtype is checked **as built**, not by its flags: only booleans, integers, floats,
complex numbers and byte/unicode strings, without fields or sub-arrays, and a dtype's pickled
state may not change it into anything else (a forged state that clears an object dtype's flags
would otherwise let raw bytes be read as pointers). Arrays and scalars are rebuilt only with
such dtypes.

After loading, the result is walked once per distinct object (shared references are visited
once, so a few hundred bytes of nested references cannot make the walk exponential), within
limits on depth and on the number of objects: anything but plain containers, numbers, strings,
bytes, numeric numpy arrays and stubs is refused as well, and so is more than
``MAX_ARRAY_ELEMENTS`` elements in one array or ``MAX_FILE_ELEMENTS`` in the whole result (shared
references expanded: a list of a million references to one large array is as large as a copy).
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


PLAIN_DTYPE_KINDS = frozenset("biufcSU")  # bool, int, uint, float, complex, bytes, str


def check_dtype(dt, source: str = "pickle") -> np.dtype:
    """``dt`` if it is a plain numeric/bool/string dtype equal to the one its type string
    rebuilds (so no state trickery), else UnsafePickleError."""
    if not isinstance(dt, np.dtype):
        raise UnsafePickleError(f"{source}: expected a numpy dtype, got {type(dt).__name__}")
    if dt.kind not in PLAIN_DTYPE_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise UnsafePickleError(f"{source}: numpy dtype {dt.str!r} (kind {dt.kind!r}) is not plain data")
    canon = np.dtype(dt.str)
    if dt != canon or dt.itemsize != canon.itemsize or dt.flags != canon.flags or dt.hasobject:
        raise UnsafePickleError(f"{source}: numpy dtype {dt.str!r} with a forged state")
    return dt


def _safe_dtype(spec, align=False, copy=False):
    if not isinstance(spec, str):
        raise UnsafePickleError(f"numpy dtype from a {type(spec).__name__} is not allowed")
    return check_dtype(np.dtype(spec, align, copy))


def _safe_scalar(dtype, *args):
    return _numpy_core().multiarray.scalar(check_dtype(dtype), *args)


def _safe_frombuffer(buf, dtype, shape, order):
    return _numpy_core().numeric._frombuffer(buf, check_dtype(dtype), shape, order)


_ALLOWED_BUILTINS = {"set": set, "frozenset": frozenset, "slice": slice, "complex": complex, "object": object}


def _allowed_global(module: str, name: str):
    if module in ("builtins", "__builtin__") and name in _ALLOWED_BUILTINS:
        return _ALLOWED_BUILTINS[name]
    if module in ("copyreg", "copy_reg") and name == "_reconstructor":
        return _safe_object_reconstructor
    if module == "_codecs" and name == "encode":
        return _latin1_encode
    if module == "numpy" and name == "dtype":
        return _safe_dtype
    if module == "numpy" and name == "ndarray":  # only as the class argument of _reconstruct
        return NDARRAY_TOKEN
    for prefix in ("numpy.core.", "numpy._core."):
        if module.startswith(prefix):
            sub = module[len(prefix):]
            if sub == "multiarray" and name == "_reconstruct":
                return _safe_reconstruct
            if sub == "multiarray" and name == "scalar":
                return _safe_scalar
            if sub == "numeric" and name == "_frombuffer":  # protocol-5 ndarray pickles
                return _safe_frombuffer
    return None


class _NdarrayToken:
    """What ``numpy.ndarray`` resolves to inside a pickle: a name ``_reconstruct`` accepts, not the
    class. The class itself is a constructor — ``ndarray((10**10,), 'f8')`` allocates without
    data, ``ndarray(shape, dtype, buffer, 0, (0,))`` makes a huge zero-stride view of a few
    bytes — so a pickle may never call it; an array's elements must come from the pickle's own
    bytes (BUILD state or a protocol-5 buffer)."""

    def __repr__(self):
        return "<numpy.ndarray (reconstruction only)>"


NDARRAY_TOKEN = _NdarrayToken()


def _safe_reconstruct(cls, shape, typecode):
    if cls is not NDARRAY_TOKEN:
        raise UnsafePickleError(f"numpy _reconstruct of {getattr(cls, '__name__', cls)!r} is not allowed")
    # numpy pickles an empty placeholder ((0,)) and fills it from the BUILD state's bytes; any
    # other shape would allocate uninitialised memory the pickle never paid for.
    if not isinstance(shape, tuple) or not all(isinstance(n, int) and n >= 0 for n in shape) or 0 not in shape:
        raise UnsafePickleError(f"numpy _reconstruct with shape {shape!r}: only the empty placeholder is allowed")
    return _numpy_core().multiarray._reconstruct(np.ndarray, shape, typecode)


def _safe_object_reconstructor(cls, base, state):
    """copyreg._reconstructor (how protocol 0-1 pickles rebuild plain class instances) for stubs only."""
    if not (isinstance(cls, type) and issubclass(cls, Stub)) or base is not object:
        raise UnsafePickleError(f"copyreg._reconstructor of {getattr(cls, '__name__', cls)!r} is not allowed")
    return object.__new__(cls)


class RestrictedUnpickler(pickle._Unpickler):
    """The pure-Python unpickler (its opcodes can be hooked; the C one's cannot) with a
    restricted ``find_class`` and a BUILD step that checks numpy state before and after."""

    dispatch = dict(pickle._Unpickler.dispatch)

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

    def load_build(self):
        state, inst = self.stack[-1], self.stack[-2]
        if isinstance(inst, np.ndarray):
            # ndarray state: (version, shape, dtype, is_fortran, raw data or list)
            if not (isinstance(state, tuple) and len(state) >= 4):
                raise UnsafePickleError(f"{self.source}: malformed ndarray state")
            check_dtype(state[-3], self.source)
        elif isinstance(inst, np.dtype):
            check_dtype(inst, self.source)
        elif isinstance(inst, np.generic):
            raise UnsafePickleError(f"{self.source}: state for a numpy scalar is not allowed")
        pickle._Unpickler.load_build(self)
        if isinstance(inst, np.dtype):
            check_dtype(inst, self.source)
        elif isinstance(inst, np.ndarray):
            check_dtype(inst.dtype, self.source)

    dispatch[pickle.BUILD[0]] = load_build


_PLAIN = (str, bytes, int, float, bool, complex, type(None))
MAX_DEPTH = 100
MAX_PICKLE_BYTES = 512 << 20  # MANO files are ~ 20 MB, meta pickles a few kB
MAX_EXPANDED = 10_000_000
# Array elements, counted with shared references expanded: per array and per file. The largest
# legitimate pickles (MANO models ~1.2 M elements, ShapeNet caches a few million) sit far below.
MAX_ARRAY_ELEMENTS = 64_000_000
MAX_FILE_ELEMENTS = 128_000_000


def _children(x) -> list:
    if isinstance(x, Stub):
        return [getattr(x, "state", None), *getattr(x, "args", ())]
    if isinstance(x, dict):
        return [v for kv in x.items() for v in kv]
    if isinstance(x, (list, tuple, set, frozenset)):
        return list(x)
    return []


def check_plain(obj, source: str = "pickle", max_expanded: int = MAX_EXPANDED) -> None:
    """Raise UnsafePickleError unless ``obj`` is plain data (see the module docstring).

    The work is bounded by the pickle's own size: each distinct object is visited once, and the
    size the structure would have with its shared references expanded (what any later code that
    walks it, numpy's ``asarray`` included, would face) is computed from those visits and
    refused beyond ``max_expanded`` nodes — a few hundred bytes of ``x = [x, x]`` describe 2^60.
    Reference cycles and nesting deeper than ``MAX_DEPTH`` are refused too."""
    expanded: dict[int, int] = {}
    elements: dict[int, int] = {}  # array elements under each object, shared references expanded
    open_: set[int] = set()
    stack = [(obj, 0, False)]
    while stack:
        x, depth, finish = stack.pop()
        if isinstance(x, _PLAIN):
            continue
        i = id(x)
        if finish:
            open_.discard(i)
            kids = _children(x)
            n = 1 + sum(expanded.get(id(c), 1) for c in kids)
            if n > max_expanded:
                raise UnsafePickleError(f"{source}: more than {max_expanded} objects once shared references "
                                        "are expanded")
            e = sum(elements.get(id(c), 0) for c in kids)
            if e > MAX_FILE_ELEMENTS:
                raise UnsafePickleError(f"{source}: more than {MAX_FILE_ELEMENTS} array elements once shared "
                                        "references are expanded")
            expanded[i], elements[i] = n, e
            continue
        if i in expanded:
            continue
        if depth > MAX_DEPTH:
            raise UnsafePickleError(f"{source}: nesting deeper than {MAX_DEPTH}")
        if isinstance(x, (np.generic, np.ndarray)):
            check_dtype(x.dtype, source)
            if isinstance(x, np.ndarray):
                if x.size > MAX_ARRAY_ELEMENTS:
                    raise UnsafePickleError(f"{source}: an array of {x.size} elements (limit {MAX_ARRAY_ELEMENTS})")
            expanded[i], elements[i] = 1, int(x.size) if isinstance(x, np.ndarray) else 1
            continue
        if not isinstance(x, (Stub, dict, list, tuple, set, frozenset)):
            raise UnsafePickleError(f"{source}: holds a {type(x).__name__}, which is not plain data")
        open_.add(i)
        stack.append((x, depth, True))
        for c in _children(x):
            if id(c) in open_:
                raise UnsafePickleError(f"{source}: holds a reference cycle")
            stack.append((c, depth + 1, False))


# --- torch tensors without torch ----------------------------------------------------------------
# torch.<Type>Storage -> numpy dtype (little-endian). bfloat16, complex and quantized storages
# have no plain numpy equivalent here and are refused.
TORCH_STORAGE_DTYPES = {
    "FloatStorage": "<f4", "DoubleStorage": "<f8", "HalfStorage": "<f2", "LongStorage": "<i8",
    "IntStorage": "<i4", "ShortStorage": "<i2", "CharStorage": "|i1", "ByteStorage": "|u1", "BoolStorage": "|b1",
}
TORCH_LEGACY_MAGIC = 0x1950a86a20f9469cfc6c
TORCH_LEGACY_PROTOCOL = 1001


class _StorageType:
    """What ``torch.<Type>Storage`` resolves to inside a storage blob: its numpy dtype only."""

    def __init__(self, name):
        self.name, self.dtype = name, np.dtype(TORCH_STORAGE_DTYPES[name])


class _StorageUnpickler(RestrictedUnpickler):
    """The pickle of one storage inside a legacy blob: a persistent id
    ``("storage", torch.<Type>Storage, key, location, numel, view_metadata)`` and nothing else."""

    def __init__(self, file, **kwargs):
        super().__init__(file, **kwargs)
        self.storages: dict[str, tuple[np.dtype, int]] = {}

    def find_class(self, module, name):
        if module == "torch" and name in TORCH_STORAGE_DTYPES:
            return _StorageType(name)
        raise UnsafePickleError(f"{self.source}: refused to load {module}.{name} inside a tensor's storage")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 6 and pid[0] == "storage" and isinstance(pid[1], _StorageType)
                and isinstance(pid[2], str) and isinstance(pid[4], int) and 0 <= pid[4] <= MAX_ARRAY_ELEMENTS
                and pid[5] is None):
            raise UnsafePickleError(f"{self.source}: a tensor storage id {str(pid)[:80]!r} is not a plain storage")
        self.storages[pid[2]] = (pid[1].dtype, pid[4])
        return ("storage", pid[2])


def _torch_load_from_bytes(source: str):
    def load_from_bytes(blob):
        if not isinstance(blob, (bytes, bytearray)):
            raise UnsafePickleError(f"{source}: a tensor storage from a {type(blob).__name__}")
        f = io.BytesIO(bytes(blob))

        def plain(what):
            try:
                return RestrictedUnpickler(f, source=source).load()
            except UnsafePickleError:
                raise
            except Exception as e:  # noqa: BLE001 - a truncated blob raises many kinds
                raise UnsafePickleError(f"{source}: a tensor storage's {what} does not read ({e})") from None

        if plain("magic number") != TORCH_LEGACY_MAGIC or plain("protocol") != TORCH_LEGACY_PROTOCOL:
            raise UnsafePickleError(f"{source}: a tensor storage is not in torch's legacy format")
        info = plain("system info")
        if not isinstance(info, dict) or info.get("little_endian") is not True:
            raise UnsafePickleError(f"{source}: a tensor storage that is not little-endian")
        up = _StorageUnpickler(f, source=source)
        try:
            ref = up.load()
        except UnsafePickleError:
            raise
        except Exception as e:  # noqa: BLE001
            raise UnsafePickleError(f"{source}: a tensor storage does not read ({e})") from None
        keys = plain("key list")
        if not (isinstance(ref, tuple) and len(ref) == 2 and isinstance(keys, list) and keys == [ref[1]]
                and ref[1] in up.storages):
            raise UnsafePickleError(f"{source}: a tensor storage blob with other than one storage")
        dtype, numel = up.storages[ref[1]]
        head = f.read(8)
        if len(head) != 8 or int.from_bytes(head, "little", signed=True) != numel:
            raise UnsafePickleError(f"{source}: a tensor storage's element count differs from its id")
        raw = f.read(numel * dtype.itemsize)
        if len(raw) != numel * dtype.itemsize:
            raise UnsafePickleError(f"{source}: a tensor storage holds fewer bytes than its {numel} elements")
        return _TorchStorage(np.frombuffer(raw, dtype).copy())
    return load_from_bytes


class _TorchStorage:
    """A storage read from its blob: only ``_rebuild_tensor_v2`` accepts it (it is not plain
    data, so a pickle cannot keep one as a value)."""

    def __init__(self, array):
        self.array = array


def _torch_rebuild_tensor_v2(source: str):
    def rebuild(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
        if not isinstance(storage, _TorchStorage):
            raise UnsafePickleError(f"{source}: _rebuild_tensor_v2 of a {type(storage).__name__}, not a storage")
        if not (isinstance(size, tuple) and isinstance(stride, tuple) and len(size) == len(stride)
                and all(isinstance(n, int) and n >= 0 for n in (*size, *stride, offset))):
            raise UnsafePickleError(f"{source}: a tensor with size {size!r}, stride {stride!r}, offset {offset!r}")
        n = int(np.prod(size, dtype=np.int64)) if size else 1
        contiguous, acc = [], 1
        for d in reversed(size):
            contiguous.insert(0, acc)
            acc *= d
        if n > 1 and any(st != c for st, c, d in zip(stride, contiguous, size) if d > 1):
            raise UnsafePickleError(f"{source}: a tensor that is not C-contiguous (stride {stride!r})")
        if offset + n > len(storage.array):
            raise UnsafePickleError(f"{source}: a tensor reaching past its storage ({offset} + {n} > "
                                    f"{len(storage.array)})")
        if hooks not in (None, {}) or metadata not in (None, {}):
            raise UnsafePickleError(f"{source}: a tensor with backward hooks or metadata")
        return storage.array[offset:offset + n].reshape(size).copy()
    return rebuild


def _torch_globals(source: str) -> dict:
    import collections

    return {("torch._utils", "_rebuild_tensor_v2"): _torch_rebuild_tensor_v2(source),
            ("torch.storage", "_load_from_bytes"): _torch_load_from_bytes(source),
            ("collections", "OrderedDict"): collections.OrderedDict}


def loads(data: bytes, *, source: str = "pickle", stub_modules=(), extra=None, torch_tensors: bool = False):
    """Unpickle plain data from bytes. Python 2 pickles are read with latin-1, as the datasets need.
    ``torch_tensors``: tensors (pickled with plain ``pickle.dump``) come back as numpy arrays,
    without torch (see the module docstring)."""
    if torch_tensors:
        extra = {**_torch_globals(source), **(extra or {})}
    try:
        obj = RestrictedUnpickler(io.BytesIO(data), source=source, stub_modules=stub_modules, extra=extra,
                                  encoding="latin1").load()
    except UnsafePickleError as e:
        msg = str(e)
        if not msg.startswith(source):  # raised by a numpy factory, which does not know the file
            msg = f"{source}: {msg.removeprefix('pickle: ')}"
        raise UnsafePickleError(msg) from None
    except Exception as e:  # noqa: BLE001 - truncated or malformed pickles raise many kinds
        raise pickle.UnpicklingError(f"{source}: not a readable pickle ({type(e).__name__}: {e})") from None
    check_plain(obj, source)
    return obj


def load(path, *, stub_modules=(), extra=None, torch_tensors: bool = False):
    """Unpickle plain data from a file; errors name the file."""
    from hodata.files import read_regular_file

    path = Path(path)
    try:
        data = read_regular_file(path, MAX_PICKLE_BYTES)
    except ValueError as e:
        raise pickle.UnpicklingError(str(e)) from None
    return loads(data, source=str(path), stub_modules=stub_modules, extra=extra, torch_tensors=torch_tensors)
