"""Hostile pickles in every pickle path (HO-3D meta, ObMan meta, ShapeNet mesh caches, MANO):
a forged object array (an object dtype whose flags were cleared, raw bytes as the 'pointers')
and a tiny pickle of shared references whose naive walk is exponential. Loading happens in
subprocesses with a timeout, so a regression shows as a failure, not a crashed test run."""

import json
import pickle
import shutil
import subprocess
import sys

import numpy as np
import pytest

from helpers import run_hodata
from hodata import safe_pickle
from hodata.synthetic import ho3d as gen_ho3d
from hodata.synthetic import obman as gen_obman

_core = getattr(np, "_core", None) or np.core


class ForgedDtype:
    """Pickles as np.dtype('O8') with a state that clears its 'has object' flags."""

    def __reduce__(self):
        return (np.dtype, ("O8", False, True), (3, "|", None, None, None, -1, -1, 0))


class ForgedObjectArray:
    """Pickles as a 3-element object array whose 'pointers' are the bytes 0x41..."""

    def __reduce__(self):
        return (_core.multiarray._reconstruct, (np.ndarray, (0,), b"b"),
                (1, (3,), ForgedDtype(), False, b"\x41" * 24))


class ForgedFloatDtype:
    """A float64 dtype whose state claims another item size."""

    def __reduce__(self):
        return (np.dtype, ("f8", False, True), (3, "<", None, None, None, 16, 1, 0))


def shared_reference_bomb(levels=60):
    x = []
    for _ in range(levels):
        x = [x, x]
    return x


def test_the_unpickler_refuses_forged_dtypes_and_bounds_its_walk():
    for bad in (ForgedObjectArray(), ForgedDtype(), ForgedFloatDtype(), {"k": [ForgedObjectArray()]}):
        data = pickle.dumps(bad, protocol=2)
        code = ("import sys, pickle; from hodata import safe_pickle\n"
                "try:\n    x = safe_pickle.loads(sys.stdin.buffer.read())\n"
                "except safe_pickle.UnsafePickleError as e:\n    print('refused:', e); sys.exit(0)\n"
                "import numpy as np; np.asarray(x, dtype=object).tolist(); print('ACCEPTED'); sys.exit(1)\n")
        p = subprocess.run([sys.executable, "-c", code], input=data, capture_output=True, timeout=60)
        assert p.returncode == 0 and b"refused" in p.stdout and b"not plain data" in p.stdout + p.stderr or \
            b"forged" in p.stdout, (p.returncode, p.stdout, p.stderr[-500:])
    bomb = pickle.dumps(shared_reference_bomb(), protocol=2)
    assert len(bomb) < 500
    with pytest.raises(safe_pickle.UnsafePickleError, match="shared references"):
        safe_pickle.loads(bomb)  # bounded: refused at once, before any caller expands it
    shared = [np.zeros(3)] * 1000  # ordinary sharing is fine
    assert len(safe_pickle.loads(pickle.dumps({"a": shared, "b": shared}))["a"]) == 1000
    loop = []
    loop.append(loop)
    with pytest.raises(safe_pickle.UnsafePickleError, match="cycle"):
        safe_pickle.loads(pickle.dumps(loop))
    # plain data of every protocol still loads, numeric/bool/string dtypes included
    d = {"a": np.arange(4.0), "i": np.int16(3), "s": np.array(["ab", "c"]), "b": np.array([True]), "c": 1 + 2j}
    for proto in range(6):
        back = safe_pickle.loads(pickle.dumps(d, protocol=proto))
        assert np.array_equal(back["a"], d["a"]) and back["i"] == 3 and back["s"].tolist() == ["ab", "c"]


def _rewrite_pickle(path, key, value):
    meta = safe_pickle.load(path)
    meta[key] = value
    with open(path, "wb") as f:
        pickle.dump(meta, f, protocol=2)


def _convert(*args, workers):
    return subprocess.run([sys.executable, "-m", "hodata", "convert", *map(str, args), "--workers", str(workers),
                           "--no-progress"], capture_output=True, text=True, timeout=180)


@pytest.fixture(scope="module")
def ho3d_tree(tmp_path_factory):
    return gen_ho3d.generate(tmp_path_factory.mktemp("hostile_ho3d") / "HO3D_v2", frames_per_sequence=1, seed=3)


@pytest.mark.parametrize("workers", [1, 2])
def test_ho3d_meta_with_a_forged_array_is_rejected(ho3d_tree, tmp_path, workers):
    root = tmp_path / "HO3D"
    shutil.copytree(ho3d_tree.root, root)
    seq, fid = ho3d_tree.train[0].split("/")
    _rewrite_pickle(root / "train" / seq / "meta" / f"{fid}.pkl", "handJoints3D", ForgedObjectArray())
    seq2, fid2 = ho3d_tree.train[1].split("/")
    _rewrite_pickle(root / "train" / seq2 / "meta" / f"{fid2}.pkl", "handBeta", shared_reference_bomb())
    out = tmp_path / "out"
    p = _convert("--dataset", "ho3d", "--root", root, "--split", "train", "--out", out, workers=workers)
    assert p.returncode == 0, p.stderr[-2000:]
    rej = {(r["sequence"], f"{r['frame']:04d}"): r["reason"] for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())}
    assert "not plain data" in rej[(seq, fid)] and f"{fid}.pkl" in rej[(seq, fid)]
    assert "shared references" in rej[(seq2, fid2)]  # refused in bounded time and memory
    assert json.loads((out / "manifest.json").read_text())["counts"]["written"] == len(ho3d_tree.train) - 2


@pytest.fixture(scope="module")
def obman_tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("hostile_obman")
    return gen_obman.generate(base / "obman", base / "ShapeNetCore.v2", seed=5)


def test_obman_meta_and_shapenet_cache_with_forged_arrays_are_rejected(obman_tree, tmp_path):
    root, sn = tmp_path / "obman", tmp_path / "ShapeNetCore.v2"
    shutil.copytree(obman_tree.root, root)
    shutil.copytree(obman_tree.shapenet_root, sn)
    sid = obman_tree.ids["train"][0]
    _rewrite_pickle(root / "train" / "meta" / f"{sid}.pkl", "coords_3d", ForgedObjectArray())
    pkl = next(m["pkl"] for m in obman_tree.models.values() if m["pkl"] is not None)
    cache = sn / pkl.relative_to(obman_tree.shapenet_root)
    with open(cache, "wb") as f:
        pickle.dump({"vertices": ForgedObjectArray(), "faces": np.zeros((1, 3), np.int64)}, f, protocol=2)
    out = tmp_path / "out"
    p = _convert("--dataset", "obman", "--root", root, "--shapenet-root", sn, "--split", "train", "--out", out,
                 workers=2)
    assert p.returncode == 0, p.stderr[-2000:]
    reasons = [r["reason"] for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())]
    assert any("not plain data" in r and f"{sid}.pkl" in r for r in reasons), reasons
    assert any("model_normalized.pkl" in r and "not plain data" in r for r in reasons), reasons


def test_a_mano_file_with_a_forged_array_is_refused(tmp_path):
    d = tmp_path / "mano"
    d.mkdir()
    with open(d / "MANO_RIGHT.pkl", "wb") as f:
        pickle.dump({"v_template": ForgedObjectArray(), "f": np.zeros((1, 3))}, f, protocol=2)
    code = ("import sys; from hodata import mano\nfrom hodata.errors import UsageError\n"
            f"try:\n    mano.load_mano({str(d / 'MANO_RIGHT.pkl')!r}, use_cache=False)\n"
            "except UsageError as e:\n    print(e); sys.exit(0)\nsys.exit(1)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "not plain data" in p.stdout, (p.returncode, p.stdout, p.stderr[-500:])
    p = run_hodata("convert", "--dataset", "dexycb", "--root", tmp_path, "--split", "s0-train", "--out",
                   tmp_path / "o", "--mano-dir", d)
    assert p.returncode == 2 and "Traceback" not in p.stderr


class _Encode:
    """Pickles as _codecs.encode(text, codec): how protocol 2 writes bytes, and a way to reach
    any codec (zlib, bz2, ...) from a pickle."""

    def __init__(self, text, codec):
        self.text, self.codec = text, codec

    def __reduce__(self):
        import codecs

        return (codecs.encode, (self.text, self.codec))


def test_the_unpickler_encodes_latin1_only():
    raw = bytes(range(256))
    assert safe_pickle.loads(pickle.dumps(raw, protocol=2)) == raw  # protocol 2 writes bytes this way
    for name in ("latin1", "latin-1", "Latin_1", "ISO-8859-1", "iso8859_1"):
        assert safe_pickle.loads(pickle.dumps(_Encode("\xe9t\xe9", name), protocol=2)) == b"\xe9t\xe9", name
    for name in ("utf-8", "zlib_codec", "rot13", "latin2", "cp1252"):
        with pytest.raises(safe_pickle.UnsafePickleError, match="codec"):
            safe_pickle.loads(pickle.dumps(_Encode("abc", name), protocol=2))


@pytest.mark.parametrize("dtype", ["f4", "<f8", ">i2", "u1", "|b1", "c16", "S3", "<U5"])
def test_plain_dtypes_pass_and_arrays_of_them_load(dtype):
    dt = np.dtype(dtype)
    assert safe_pickle.check_dtype(dt) is dt
    a = np.zeros(3, dt)
    np.testing.assert_array_equal(safe_pickle.loads(pickle.dumps(a, protocol=2)), a)


@pytest.mark.parametrize("dtype, words", [
    ("O", "not plain data"), ("V8", "not plain data"), ([("x", "f4"), ("y", "i4")], "not plain data"),
    (("f4", (2,)), "not plain data"), ("M8[s]", "not plain data"), ("m8[s]", "not plain data"),
])
def test_dtypes_that_are_not_plain_data_are_refused_also_inside_a_pickle(dtype, words):
    dt = np.dtype(dtype)
    with pytest.raises(safe_pickle.UnsafePickleError, match=words):
        safe_pickle.check_dtype(dt)
    if dt.hasobject or dt.subdtype is not None:
        # an object array pickles its items, not a buffer (ForgedObjectArray covers the buffer
        # form); numpy turns a subarray dtype into the array's shape, leaving plain float32
        return
    with pytest.raises(safe_pickle.UnsafePickleError):
        safe_pickle.loads(pickle.dumps(np.zeros(2, dt), protocol=2))


def test_check_dtype_refuses_what_is_not_a_dtype():
    for bad in ("f4", np.float32, 4, None):
        with pytest.raises(safe_pickle.UnsafePickleError, match=f"expected a numpy dtype, got {type(bad).__name__}$"):
            safe_pickle.check_dtype(bad)



def _stub_pickle(state: bytes) -> bytes:
    """A protocol-2 pickle of ``fakestub.Ch`` (a class of a stubbed module) with ``state`` (the
    opcodes of one value) as its BUILD state: NEWOBJ of the class, then BUILD."""
    return b"\x80\x02cfakestub\nCh\n)\x81" + state + b"b."


def test_a_stubs_state_is_walked_like_any_other_value():
    """A stubbed class's pickled state is plain data, held to the same rules: a pickle can make a
    bare ``object()`` (builtins.object is allowed, for copyreg's protocol 0-1 path), and inside a
    stub's state it is refused as it is anywhere else."""
    plain = safe_pickle.loads(_stub_pickle(b"}X\x01\x00\x00\x00xK\x07s"), stub_modules=("fakestub",))
    assert isinstance(plain, safe_pickle.Stub) and plain.state == {"x": 7}
    assert (plain.module, plain.qualname) == ("fakestub", "Ch")
    bare_object = b"cbuiltins\nobject\n)\x81"  # NEWOBJ: object.__new__(object)
    with pytest.raises(safe_pickle.UnsafePickleError, match="holds a object, which is not plain data"):
        safe_pickle.loads(_stub_pickle(b"}X\x01\x00\x00\x00x" + bare_object + b"s"), stub_modules=("fakestub",))
    with pytest.raises(safe_pickle.UnsafePickleError, match="holds a object"):
        safe_pickle.loads(b"\x80\x02]" + bare_object + b"a.")  # the same object outside a stub
    loop = safe_pickle.Stub()
    loop.state = [loop]
    with pytest.raises(safe_pickle.UnsafePickleError, match="cycle"):
        safe_pickle.check_plain(loop)
    wide = safe_pickle.Stub([0] * 20)  # constructor arguments count as well
    with pytest.raises(safe_pickle.UnsafePickleError, match="more than 10 objects"):
        safe_pickle.check_plain(wide, max_expanded=10)


def test_copyregs_reconstructor_rebuilds_stubs_only():
    """copyreg._reconstructor(cls, base, state) is admitted for protocol 0-1 pickles of stubbed
    classes, and only with base ``object``: any other class or base is refused by the loader
    itself, before the walk of the result."""
    ok = safe_pickle.loads(b"ccopyreg\n_reconstructor\n(cfakestub\nCh\ncbuiltins\nobject\nNtR.",
                           stub_modules=("fakestub",))
    assert isinstance(ok, safe_pickle.Stub)
    for cls, base, name in ((b"cbuiltins\nobject\n", b"cbuiltins\nobject\n", "object"),
                            (b"cfakestub\nCh\n", b"cbuiltins\nset\n", "Ch")):
        with pytest.raises(safe_pickle.UnsafePickleError, match=f"_reconstructor of '{name}' is not allowed"):
            safe_pickle.loads(b"ccopyreg\n_reconstructor\n(" + cls + base + b"NtR.", stub_modules=("fakestub",))


def test_files_are_read_without_tensors_unless_asked(tmp_path):
    """``load`` (a file) admits torch's tensor globals only with torch_tensors=True, as ``loads``
    does: a HO-3D or ObMan meta file must not reach the tensor path."""
    from hodata.synthetic import torch_pickle

    path = tmp_path / "general_info.pkl"
    path.write_bytes(torch_pickle.dumps({"x": torch_pickle.Tensor(np.arange(6, dtype=np.float32))}))
    with pytest.raises(safe_pickle.UnsafePickleError, match=r"refused to load torch\._utils\._rebuild_tensor_v2"):
        safe_pickle.load(path)
    np.testing.assert_array_equal(safe_pickle.load(path, torch_tensors=True)["x"], np.arange(6, dtype=np.float32))


def test_a_storage_blob_names_torchs_storage_types_only():
    from hodata.synthetic import torch_pickle

    raw = torch_pickle.dumps({"x": torch_pickle.Tensor(np.arange(6, dtype=np.float32))})
    assert raw.count(b"ctorch\nFloatStorage\n") == 1
    for module, name in ((b"evilx", b"FloatStorage"), (b"torch", b"FloatStoragf")):  # same lengths
        forged = raw.replace(b"ctorch\nFloatStorage\n", b"c" + module + b"\n" + name + b"\n")
        with pytest.raises(safe_pickle.UnsafePickleError,
                           match=f"refused to load {module.decode()}.{name.decode()} inside a tensor's storage"):
            safe_pickle.loads(forged, torch_tensors=True)


def test_refusals_name_the_file_once(tmp_path):
    """A refusal raised deep inside (a numpy dtype factory knows no file) names the file it came
    from, not a placeholder, and only once."""
    path = tmp_path / "meta.pkl"
    path.write_bytes(pickle.dumps({"v": np.zeros(2, "V8")}, protocol=2))
    with pytest.raises(safe_pickle.UnsafePickleError) as e:
        safe_pickle.load(path)
    assert str(e.value).startswith(f"{path}: numpy dtype '|V8' (kind 'V') is not plain data"), str(e.value)
    with pytest.raises(safe_pickle.UnsafePickleError) as e:
        safe_pickle.loads(path.read_bytes())
    assert str(e.value).startswith("pickle: numpy dtype '|V8'"), str(e.value)


def test_a_persistent_id_is_refused():
    """Persistent ids are how a pickle asks its loader for outside objects; plain data has none."""
    with pytest.raises(safe_pickle.UnsafePickleError, match="pickle: refused a persistent id"):
        safe_pickle.loads(b"\x80\x02X\x01\x00\x00\x00aQ.")  # BINPERSID of the string 'a'


def _tensor_pickle_of_blob(blob: bytes) -> bytes:
    """A pickle whose one value is torch.storage._load_from_bytes(blob)."""
    import struct

    return (b"\x80\x02ctorch.storage\n_load_from_bytes\n(B" + struct.pack("<I", len(blob)) + blob + b"tR.")


def test_a_storage_blobs_parts_are_refused_naming_the_file():
    """Inside a tensor's storage blob the same rules hold, and a refusal there names the file: a
    forbidden global in the blob's first pickle, and a storage id whose type is not a storage
    type (a string) while its element count is in range."""
    from hodata.synthetic import torch_pickle

    hostile = b"\x80\x02cos\nsystem\n."  # a first pickle naming os.system
    with pytest.raises(safe_pickle.UnsafePickleError, match=r"^meta\.pkl: refused to load os\.system"):
        safe_pickle.loads(_tensor_pickle_of_blob(hostile), source="meta.pkl", torch_tensors=True)
    # the generator's blob of a real storage, its type global turned into the string "FloatStorage"
    real = torch_pickle._storage_blob(np.arange(2, dtype=np.float32))
    blob = real.replace(b"ctorch\nFloatStorage\n", torch_pickle._str("FloatStorage"))
    assert blob != real
    with pytest.raises(safe_pickle.UnsafePickleError, match="holds a _TorchStorage"):  # the real one reads
        safe_pickle.loads(_tensor_pickle_of_blob(real), torch_tensors=True)           # (a bare storage: no value)
    with pytest.raises(safe_pickle.UnsafePickleError, match="is not a plain storage"):
        safe_pickle.loads(_tensor_pickle_of_blob(blob), torch_tensors=True)


def test_numpys_reconstruct_is_admitted_for_ndarray_placeholders_only():
    """numpy.core.multiarray._reconstruct(cls, shape, typecode) with ``numpy.ndarray`` and the
    empty placeholder shape is how every ndarray pickle starts; another class, or a shape that
    would allocate memory the pickle holds no bytes for, is refused naming what was asked."""
    rec = b"\x80\x02cnumpy.core.multiarray\n_reconstruct\n("
    for cls, shape, words in ((b"cbuiltins\nset\n", b"K\x00\x85", "numpy _reconstruct of 'set' is not allowed"),
                              (b"cnumpy\nndarray\n", b"J\x00\xe1\xf5\x05\x85",
                               r"numpy _reconstruct with shape \(100000000,\): only the empty placeholder")):
        with pytest.raises(safe_pickle.UnsafePickleError, match=words):
            safe_pickle.loads(rec + cls + shape + b"C\x01btR.")
    assert safe_pickle.loads(rec + b"cnumpy\nndarray\nK\x00\x85C\x01btR.").shape == (0,)
