"""Hostile inputs of the third red-team round: shard names that escape the output, YAML alias
bombs in recipes and configs, pickles that build arrays from nothing. Each hostile file is built
here; each case must end in one clear line and exit 2 (or a rejected sample), within bounds."""

import pickle
import resource
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from helpers import one_line_error, run_hodata

from hodata import plainyaml, safe_pickle


@pytest.mark.parametrize("name", ["../victim", "sub/x", "/tmp/abs", ".hidden", "a b", "", "x" * 200, "..", "a\\b"])
def test_convert_refuses_a_name_that_is_not_one_plain_component(meta_tree, tmp_path, name):
    out = tmp_path / "out"
    victim = tmp_path / "victim-000000.tar"
    victim.write_bytes(b"the user's own file")
    p = run_hodata("convert", "--dataset", "dexycb", "--root", meta_tree, "--split", "s0-val", "--out", out,
                   "--name", name, "--dry-run", "--no-progress")
    assert p.returncode == 2, p.stderr
    assert "--name" in one_line_error(p)
    assert victim.read_bytes() == b"the user's own file"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["victim-000000.tar"]  # nothing written anywhere


def test_plain_names_are_accepted_and_the_shards_carry_them(dex_tree, tmp_path):
    out = tmp_path / "out"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--name", "my.set_v2-A", "--shard-size", "100", "--no-progress", check=0)
    assert sorted(p.name for p in out.glob("*.tar")) == ["my.set_v2-A-000000.tar", "my.set_v2-A-000001.tar"]


def test_shard_names_cannot_be_built_outside_the_output():
    from hodata.errors import UsageError
    from hodata.output import shard_name, stats_name

    assert shard_name("dexycb-s0-val", 3) == "dexycb-s0-val-000003.tar"
    for bad in ("../x", "a/b", ".x"):
        with pytest.raises(UsageError):
            shard_name(bad, 0)
        with pytest.raises(UsageError):
            stats_name(bad, 0)


def _alias_bomb(levels: int = 9, width: int = 9) -> str:
    """``levels`` nested anchors of ``width`` references each: width**levels leaves (387 M here)."""
    lines = ["a0: &a0 [" + ",".join(["x"] * width) + "]"]
    for k in range(1, levels):
        lines.append(f"a{k}: &a{k} [" + ",".join([f"*a{k - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


def _limited(cmd, cwd=None, seconds=60, mem_bytes=2 << 30):
    """Run a command with a CPU-time and address-space limit; a hang or a blow-up fails the test."""
    def limits():
        resource.setrlimit(resource.RLIMIT_CPU, (seconds, seconds))
        resource.setrlimit(resource.RLIMIT_AS, (mem_bytes, mem_bytes))
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, preexec_fn=limits, timeout=seconds * 2)


def test_recipe_with_an_alias_bomb_is_refused_at_once(tmp_path):
    recipe = tmp_path / "r.yaml"
    recipe.write_text(_alias_bomb() + "name: *a8\nstages: []\n")
    assert len(recipe.read_bytes()) < 500
    p = _limited([sys.executable, "-m", "hodata", "pipeline", "run", str(recipe)], seconds=30)
    assert p.returncode == 2, p.stderr
    line = one_line_error(p)
    assert "aliases" in line and str(recipe) in line


def test_training_config_with_an_alias_bomb_is_refused_at_once(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(_alias_bomb() + "name: *a8\nout: x\ntrain: []\n")
    p = _limited([sys.executable, "-m", "hodata.model.train", "--config", str(cfg)], seconds=60, mem_bytes=6 << 30)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    assert "aliases" in p.stderr.strip().splitlines()[-1]


def test_dataset_yaml_with_an_alias_is_a_sample_error(tmp_path):
    from hodata.errors import SampleError
    from hodata.sources.reading import read_yaml

    f = tmp_path / "meta.yml"
    f.write_text("serials: &s ['1', '2']\nagain: *s\n")
    with pytest.raises(SampleError, match="aliases"):
        read_yaml(f)
    f.write_text("serials: ['1', '2']\nnote: 'a * and a & in a string are fine'\n")
    assert read_yaml(f)["serials"] == ["1", "2"]


def test_plain_yaml_size_limit():
    with pytest.raises(plainyaml.YamlRefused, match="limit"):
        plainyaml.loads("a: " + "x" * (plainyaml.MAX_BYTES + 1))
    assert plainyaml.loads("a: [1, 2]") == {"a": [1, 2]}


# --- pickles that build arrays from nothing -----------------------------------------------------
def _pk(body: bytes) -> bytes:
    """A protocol-2 pickle: PROTO 2 + body + STOP."""
    return b"\x80\x02" + body + b"."


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _tuple(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def _int(n: int) -> bytes:
    return b"I" + str(n).encode() + b"\n"


def _str(s: str) -> bytes:
    return b"X" + len(s).to_bytes(4, "little") + s.encode()


def test_calling_ndarray_directly_is_refused():
    # numpy.ndarray((4000000000,), 'f4'): 16 GB of uninitialised memory from 43 bytes
    huge = _pk(_global("numpy", "ndarray") + _tuple(_tuple(_int(4_000_000_000)), _str("f4")) + b"R")
    assert len(huge) < 60
    small = _pk(_global("numpy", "ndarray") + _tuple(_tuple(_int(8), _int(3)), _str("f4")) + b"R")
    for data in (huge, small):
        with pytest.raises(pickle.UnpicklingError):
            safe_pickle.loads(data, source="meta.pkl")


def test_reconstruct_with_a_large_placeholder_is_refused():
    core = "numpy._core.multiarray" if hasattr(np, "_core") else "numpy.core.multiarray"
    data = _pk(_global(core, "_reconstruct") + _tuple(_global("numpy", "ndarray"), _tuple(_int(2_000_000_000)),
                                                      b"U\x01b") + b"R")
    with pytest.raises(safe_pickle.UnsafePickleError, match="placeholder"):
        safe_pickle.loads(data, source="meta.pkl")


def test_copyreg_reconstructor_cannot_build_arrays():
    data = _pk(_global("copyreg", "_reconstructor") + _tuple(_global("numpy", "ndarray"), _global("numpy", "ndarray"),
                                                            _tuple(_int(1_000_000_000))) + b"R")
    with pytest.raises(pickle.UnpicklingError):
        safe_pickle.loads(data, source="meta.pkl")


def test_real_arrays_still_load_in_every_protocol():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    for proto in (0, 1, 2, 4, 5):
        back = safe_pickle.loads(pickle.dumps({"x": a, "y": [a[0], np.int64(3)]}, protocol=proto))
        np.testing.assert_array_equal(back["x"], a)
        np.testing.assert_array_equal(back["y"][0], a[0])


def test_element_budget_counts_shared_references():
    a = np.zeros(1_000_000, np.float32)  # 4 MB pickled once
    data = pickle.dumps([a] * 200, protocol=2)  # 200 M elements once expanded
    assert len(data) < 5_000_000
    with pytest.raises(safe_pickle.UnsafePickleError, match="array elements"):
        safe_pickle.loads(data)
    assert len(safe_pickle.loads(pickle.dumps([a] * 20, protocol=2))) == 20


def test_ho3d_meta_with_a_dataless_array_is_a_rejected_sample(tmp_path):
    """The converter's view: a meta pickle calling ndarray is a rejected sample, named with its file."""
    from hodata.errors import SampleError
    from hodata.sources.reading import load_pickle_dict

    f = tmp_path / "0000.pkl"
    f.write_bytes(_pk(b"}" + _str("handJoints3D") + _global("numpy", "ndarray")
                      + _tuple(_tuple(_int(21), _int(3)), _str("f4")) + b"Rs"))
    with pytest.raises(SampleError, match="0000.pkl"):
        load_pickle_dict(f)


def test_hostile_pickle_in_a_subprocess_stays_within_memory(tmp_path):
    f = tmp_path / "m.pkl"
    f.write_bytes(_pk(_global("numpy", "ndarray") + _tuple(_tuple(_int(4_000_000_000)), _str("f8")) + b"R"))
    code = textwrap.dedent(f"""
        import pickle
        from hodata import safe_pickle
        try:
            safe_pickle.load({str(f)!r})
        except pickle.UnpicklingError as e:
            print("refused:", e)
    """)
    p = _limited([sys.executable, "-c", code], seconds=30, mem_bytes=1 << 30)
    assert p.returncode == 0 and "refused:" in p.stdout and "m.pkl" in p.stdout, p.stderr


# --- images that declare a huge size -------------------------------------------------------------
def _declared(jpg: bytes, width: int, height: int) -> bytes:
    """The same JPEG with its frame header (SOF) saying width x height."""
    import struct

    i = 2
    while True:
        marker, length = jpg[i + 1], struct.unpack(">H", jpg[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            return jpg[:i + 5] + struct.pack(">HH", height, width) + jpg[i + 9:]
        i += 2 + length


def test_an_image_declaring_60000_squared_is_refused_from_its_header():
    import cv2

    from hodata import images
    from hodata.errors import SampleError

    ok, buf = cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    huge = _declared(buf.tobytes(), 60000, 60000)
    assert images.image_size(huge) == (60000, 60000)
    for call in (lambda: images.decode(huge), lambda: images.probe(huge)):
        with pytest.raises(SampleError, match="pixel budget"):
            call()
    assert images.decode_region(huge, (0, 0, 32, 32), (60000, 60000)) is None  # falls to decode(), which refuses
    assert images.decode(buf.tobytes()).shape == (64, 64, 3)  # the honest file still decodes


def test_decoding_a_huge_declared_image_is_refused_within_bounds(tmp_path):
    """Full and reduced decodes (the loader's and verify's paths) of a JPEG declaring 60000 x 60000
    refuse it within seconds and without gigabytes."""
    code = textwrap.dedent("""
        import cv2, numpy as np, struct
        from hodata import images
        from hodata.errors import SampleError
        ok, buf = cv2.imencode(".jpg", np.full((64, 64, 3), 9, np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
        jpg = buf.tobytes()
        i = 2
        while True:
            m, n = jpg[i + 1], struct.unpack(">H", jpg[i + 2:i + 4])[0]
            if m in (0xC0, 0xC1, 0xC2):
                jpg = jpg[:i + 5] + struct.pack(">HH", 60000, 60000) + jpg[i + 9:]
                break
            i += 2 + n
        for f in (lambda: images.decode(jpg), lambda: images.decode(jpg, cv2.IMREAD_REDUCED_GRAYSCALE_8)):
            try:
                f()
            except SampleError as e:
                print("refused:", e)
    """)
    p = _limited([sys.executable, "-c", code], seconds=20, mem_bytes=1 << 30)
    assert p.returncode == 0 and p.stdout.count("refused:") == 2, (p.stdout, p.stderr)


def test_libjpeg_working_memory_is_capped_in_the_region_decoder(tmp_path):
    """A progressive JPEG buffers the whole image's DCT coefficients (6 bytes a pixel at 4:4:4)
    before its first row: the region decoder caps libjpeg's working memory at 8 bytes a pixel of
    the budget + 16 MB, so such a file within the budget decodes, and the same file under a cap
    below its coefficients (set here directly) fails inside libjpeg instead of allocating them."""
    import cv2

    from hodata import images

    if not images.REGION_DECODE:
        pytest.skip("region decoder not built")
    from hodata import _jpegregion

    img = np.random.default_rng(0).integers(0, 256, (1500, 2000, 3), np.uint8)
    prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                      cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])[1].tobytes()
    base = cv2.imencode(".jpg", img)[1].tobytes()
    assert images.JPEG_MEMORY_LIMIT == 8 * images.MAX_IMAGE_PIXELS + (16 << 20)
    full = images.decode(prog)
    out, x, y = images.decode_region(prog, (100, 200, 300, 260), (2000, 1500))
    assert (x, y) == (96, 200) and np.array_equal(out[:, 8:-8], full[200:260, 104:x + out.shape[1] - 8])
    coefficients = 1500 * 2000 * 3 * 2  # 18 MB
    previous = _jpegregion.set_memory_limit(coefficients // 2)
    try:
        with pytest.raises(ValueError, match="Backing store"):
            _jpegregion.decode_region(prog, 100, 200, 300, 260, 2000, 1500)
        _jpegregion.decode_region(base, 100, 200, 300, 260, 2000, 1500)  # one scan: rows stream out
    finally:
        _jpegregion.set_memory_limit(previous)
    # at the smallest budget that admits the image, the derived cap still lets it decode
    code = textwrap.dedent(f"""
        import sys
        from hodata import images
        data = open({str(tmp_path / "p.jpg")!r}, "rb").read()
        r = images._jpegregion.decode_region(data, 100, 200, 300, 260, 2000, 1500)
        print(images.JPEG_MEMORY_LIMIT, r[1:])
    """)
    (tmp_path / "p.jpg").write_bytes(prog)
    env = {**__import__("os").environ, "HODATA_MAX_IMAGE_PIXELS": str(1500 * 2000)}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0 and p.stdout.split()[0] == str(8 * 3_000_000 + (16 << 20)), (p.stdout, p.stderr)


# --- manifests that point outside the output -----------------------------------------------------
@pytest.mark.parametrize("edit, words", [
    (lambda m: m["shards"].__setitem__(0, 1), "shards[0]"),
    (lambda m: m["shards"][0].__setitem__("samples", "40"), "shards[0]"),
    (lambda m: m["shards"][0].__setitem__("name", "../../other/x.tar"), "not a file of this folder"),
    (lambda m: m["shards"][0].__setitem__("name", "/dev/zero"), "not a file of this folder")])
def test_the_loader_refuses_a_manifest_that_verify_refuses(minus_val, tmp_path, edit, words):
    import json
    import shutil

    from hodata.errors import UsageError
    from hodata.stream import LoaderConfig, make_loader

    out = tmp_path / "out"
    shutil.copytree(minus_val, out)
    m = json.loads((out / "manifest.json").read_text())
    edit(m)
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(UsageError, match=words.replace("[", r"\[").replace("]", r"\]")):
        make_loader(LoaderConfig(dirs=[out], mode="eval", batch_size=2, num_workers=0, crop_size=32))
    p = run_hodata("verify", out, "--no-decode")
    assert p.returncode == 1 and words in p.stdout, p.stdout


def test_a_jpeg_with_a_payload_after_its_end_is_accepted_and_a_truncated_one_is_not():
    import cv2

    from hodata import images
    from hodata.errors import SampleError

    img = (np.arange(48 * 64 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    motion = jpg + b"MotionPhoto_Data" + bytes(range(256)) * 40  # a phone's appended video, 10 kB
    assert images.probe(motion) == ("jpg", 64, 48)
    assert images.trailing_bytes(motion) == len(motion) - len(jpg) and images.trailing_bytes(jpg) == 0
    np.testing.assert_array_equal(images.decode(motion), images.decode(jpg))
    with pytest.raises(SampleError, match="truncated"):
        images.probe(jpg[: len(jpg) - 100])
    # an EXIF-like APP1 segment holding a complete thumbnail (with its own EOI) does not make a
    # truncated main image look complete
    app1 = b"\xff\xe1" + (len(jpg) + 2).to_bytes(2, "big") + jpg
    with_thumb = jpg[:2] + app1 + jpg[2:]
    assert images.probe(with_thumb)[0] == "jpg"
    with pytest.raises(SampleError, match="truncated"):
        images.probe(with_thumb[: len(with_thumb) - 100])


# --- edits verify did not notice; the index's edges in the loader ----------------------------------
def _edited(minus_val, tmp_path, edit):
    import json
    import shutil

    import pyarrow.parquet as pq

    out = tmp_path / "out"
    shutil.copytree(minus_val, out)
    m = json.loads((out / "manifest.json").read_text())
    if edit in ("licence", "dataset", "preset"):
        m[edit] = "CC0 (edited)" if edit == "licence" else "something else"
    elif edit == "filters":
        m["filters"][-1]["count"] = m["filters"][-1].get("count", 0) + 1
    elif edit == "index_x1000":
        t = pq.read_table(out / "index.parquet")
        i = t.column_names.index("hand_obj_dist_mm")
        pq.write_table(t.set_column(i, "hand_obj_dist_mm", pa_multiply(t.column(i), 1000.0)), out / "index.parquet")
    elif edit == "rejects_edited":
        rej = out / "rejects.jsonl"
        rej.write_text("" if rej.read_text() else '{"key": "x", "reason": "made up"}\n')
    elif edit == "objects_json_deleted":
        (out / "objects.json").unlink()
    if edit in ("licence", "dataset", "preset", "filters"):
        (out / "manifest.json").write_text(json.dumps(m))
    return out


def pa_multiply(column, factor):
    import pyarrow.compute as pc

    return pc.multiply(column, factor)


@pytest.mark.parametrize("edit, words", [
    ("licence", "does not match its own checksum"),
    ("dataset", "does not match its own checksum"),
    ("preset", "does not match its own checksum"),
    ("filters", "does not match its own checksum"),
    ("index_x1000", "index.parquet: sha256 does not match"),
    ("rejects_edited", "rejects.jsonl: sha256 does not match"),
    ("objects_json_deleted", "objects.json: missing"),
])
def test_verify_notices_edits_of_the_fixed_files(minus_val, tmp_path, edit, words):
    out = _edited(minus_val, tmp_path, edit)
    p = run_hodata("verify", out, "--no-decode")
    assert p.returncode == 1 and words in p.stdout, p.stdout
    assert "Traceback" not in p.stderr


def test_verify_warns_of_temp_files_and_of_a_manifest_without_checksums(minus_val, tmp_path):
    import json
    import shutil

    out = tmp_path / "out"
    shutil.copytree(minus_val, out)
    first = sorted(out.glob("*.tar"))[0]
    shutil.copy(first, out / f".{first.name}.tmp-otherhost-4242")  # another host's unfinished write
    p = run_hodata("verify", out, "--no-decode")
    assert p.returncode == 0 and "warning: 1 temporary file" in p.stdout and "otherhost" in p.stdout, p.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert set(m["file_sha256"]) == {"index.parquet", "rejects.jsonl", "shardindex.json", "objects.npz",
                                     "objects.json"}
    del m["file_sha256"], m["manifest_sha256"]  # as an older hodata wrote it
    (out / "manifest.json").write_text(json.dumps(m))
    p = run_hodata("verify", out, "--no-decode")
    assert p.returncode == 0 and "records no checksums" in p.stdout, p.stdout


@pytest.mark.parametrize("damage", ["garbage", "no_key_column", "rows_dropped"])
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_the_loader_refuses_a_damaged_index_in_one_line(minus_val, tmp_path, damage, mode):
    import shutil

    import pyarrow.parquet as pq

    from hodata.errors import UsageError

    torch = pytest.importorskip("torch")  # noqa: F841
    from hodata.stream import LoaderConfig, make_loader

    out = tmp_path / "out"
    shutil.copytree(minus_val, out)
    index = out / "index.parquet"
    if damage == "garbage":
        index.write_bytes(b"PAR1" + bytes(range(256)) * 4 + b"PAR1")
    else:
        t = pq.read_table(index)
        pq.write_table(t.drop_columns(["key"]) if damage == "no_key_column" else t.slice(0, 3), index)
    with pytest.raises(UsageError, match="index.parquet") as e:
        make_loader(LoaderConfig(dirs=[out], mode=mode, batch_size=2, num_workers=0, crop_size=32))
    assert "\n" not in str(e.value)
