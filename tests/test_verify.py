"""``hodata verify`` catches a flipped byte, a truncated shard, a missing shard."""

import pytest

from helpers import one_line_error, run_hodata


@pytest.fixture()
def out(dex_tree, tmp_path):
    out = tmp_path / "out"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--shard-size", "64", "--workers", "2", "--no-progress", check=0)
    run_hodata("verify", out, check=0)
    return out


def test_flipped_byte(out):
    shard = out / "dexycb-s0-val-000001.tar"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    p = run_hodata("verify", out, check=1)
    assert "FAILED" in p.stdout and "dexycb-s0-val-000001.tar: sha256" in p.stdout
    assert "dexycb-s0-val-000000.tar" not in p.stdout


def test_truncated_shard(out):
    shard = out / "dexycb-s0-val-000002.tar"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    p = run_hodata("verify", out, check=1)
    assert "dexycb-s0-val-000002.tar" in p.stdout
    assert "truncated" in p.stdout or "unreadable tar" in p.stdout


def test_corrupt_array_names_the_sample(out):
    """A byte flipped inside a .npy member: the checksum fails and the sample is named."""
    import tarfile

    shard = out / "dexycb-s0-val-000000.tar"
    with tarfile.open(shard) as tf:
        m = next(m for m in tf.getmembers() if m.name.endswith(".joints3d.npy"))
        offset = m.offset_data
    data = bytearray(shard.read_bytes())
    data[offset: offset + 6] = b"garbag"  # destroys the npy magic
    shard.write_bytes(bytes(data))
    p = run_hodata("verify", out, check=1)
    key = m.name.split(".")[0]
    assert key in p.stdout and "joints3d.npy" in p.stdout


def test_missing_shard_and_not_an_output(out, tmp_path):
    (out / "dexycb-s0-val-000000.tar").unlink()
    p = run_hodata("verify", out, check=1)
    assert "dexycb-s0-val-000000.tar: missing" in p.stdout
    (tmp_path / "empty").mkdir()
    p = run_hodata("verify", tmp_path / "empty", check=2)  # a wrong path: a usage error
    assert "not a hodata output" in one_line_error(p)
    (tmp_path / "half").mkdir()  # shards but no manifest: an incomplete conversion, a problem found
    (tmp_path / "half" / "x-000000.tar").write_bytes(b"")
    p = run_hodata("verify", tmp_path / "half", check=1)
    assert "manifest.json: missing" in p.stdout
    p = run_hodata("verify", tmp_path / "nothing", check=2)
    assert "not a directory" in one_line_error(p)


def _verify_problems(out, *extra):
    p = run_hodata("verify", out, *extra)
    assert "Traceback" not in p.stderr, p.stderr
    return p.returncode, p.stdout


def test_verify_covers_objects_manifest_shardindex_index_and_stray_files(out, tmp_path):
    import json
    import shutil

    import numpy as np
    import pyarrow.parquet as pq

    def fresh(name):
        d = tmp_path / name
        shutil.copytree(out, d)
        return d

    rc, text = _verify_problems(out, "--workers", "2")
    assert rc == 0 and text.startswith("OK")
    d = fresh("objects_gone")
    (d / "objects.npz").unlink()
    assert "objects.npz: missing" in _verify_problems(d)[1]
    d = fresh("objects_corrupt")
    (d / "objects.npz").write_bytes(b"PK\x03\x04 not really")
    rc, text = _verify_problems(d)
    assert rc == 1 and "sha256 does not match" in text and "unreadable" in text
    d = fresh("objects_short")  # a valid table without the objects the samples use
    with np.load(d / "objects.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["ids"] = np.array(["nothing_" + str(i) for i in range(len(arrays["ids"]))])
    np.savez(d / "objects.npz", **arrays)
    assert "lacks objects of posed samples" in _verify_problems(d)[1]
    for mutate, words in ((lambda m: m.update(num_shards=99), "num_shards"),
                          (lambda m: m["shards"].pop(), "shards hold"),
                          (lambda m: m.update(shards="nope"), "shards: missing or not a list"),
                          (lambda m: m["shards"][0].pop("sha256"), "shards[0]")):
        d = fresh(f"manifest_{abs(hash(words))}")
        m = json.loads((d / "manifest.json").read_text())
        mutate(m)
        (d / "manifest.json").write_text(json.dumps(m))
        rc, text = _verify_problems(d)
        assert rc == 1 and words in text, (words, text)
    for text_ in ("[" * 100000, "[1, 2]", "{}"):
        d = fresh("manifest_text" + str(len(text_)))
        (d / "manifest.json").write_text(text_)
        rc, _ = _verify_problems(d)
        assert rc == 1
    d = fresh("shardindex")
    si = json.loads((d / "shardindex.json").read_text())
    si["shardlist"][0]["nsamples"] += 1
    (d / "shardindex.json").write_text(json.dumps(si))
    assert "shardindex.json: does not list" in _verify_problems(d)[1]
    d = fresh("stray")
    shutil.copy(d / "dexycb-s0-val-000000.tar", d / "dexycb-s0-val-000099.tar")
    assert "not listed in the manifest: dexycb-s0-val-000099.tar" in _verify_problems(d)[1]
    d = fresh("index_cols")
    t = pq.read_table(d / "index.parquet")
    pq.write_table(t.drop_columns(["hand_obj_dist_mm"]), d / "index.parquet")
    assert "columns missing: hand_obj_dist_mm" in _verify_problems(d)[1]
    # a DexYCB sample's own identity columns (subject, sequence, serial, frame) are promised too
    d = fresh("id_cols")
    t = pq.read_table(d / "index.parquet")
    pq.write_table(t.drop_columns(["serial", "subject"]), d / "index.parquet")
    assert "columns missing: serial, subject" in _verify_problems(d)[1]
    d = fresh("meta_json")  # a malformed meta.json member (a list): reported per sample, no traceback
    import tarfile

    shard = d / "dexycb-s0-val-000000.tar"
    with tarfile.open(shard) as tf:
        members = [(m, tf.extractfile(m).read()) for m in tf.getmembers()]
    import io

    with tarfile.open(shard, "w", format=tarfile.USTAR_FORMAT) as tf:
        first_meta = next(m.name for m, _ in members if m.name.endswith(".meta.json"))
        for m, data in members:
            if m.name == first_meta:
                data = b"[1, 2, 3]"
            m.size = len(data)
            tf.addfile(m, io.BytesIO(data))
    rc, text = _verify_problems(d)
    assert rc == 1 and f"sample {first_meta.split('.')[0]}" in text


def test_verify_reports_duplicate_missing_and_unplanned_keys(out, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    d = tmp_path / "keys"
    shutil.copytree(out, d)
    t = pq.read_table(d / "index.parquet")
    keys = t.column("key").to_pylist()
    plan = pq.read_table(d / "_plan" / "plan.parquet")
    # the plan loses one key and gains one: the index now has an unplanned key and the plan a lost one
    pk = plan.column("key").to_pylist()
    pk[0] = "dexycb_not_in_any_shard"
    pq.write_table(plan.set_column(plan.column_names.index("key"), "key", pa.array(pk)), d / "_plan" / "plan.parquet")
    rc, text = _verify_problems(d)
    assert rc == 1 and "not in the plan" in text and keys[0] in text
    assert "neither written nor rejected" in text and "dexycb_not_in_any_shard" in text
    d2 = tmp_path / "dups"
    shutil.copytree(out, d2)
    k2 = list(keys)
    k2[5] = k2[4]
    pq.write_table(t.set_column(t.column_names.index("key"), "key", pa.array(k2)), d2 / "index.parquet")
    assert "1 duplicate keys" in _verify_problems(d2)[1]


def test_a_shard_that_cannot_be_checked_is_a_problem_not_a_traceback(out):
    """check_shard (each worker's unit of work) reports what went wrong as a problem of that shard
    and goes on: here a shard entry without its checksum, as a hand-edited manifest could have."""
    import json

    from hodata.verify import check_shard

    sh = dict(json.loads((out / "manifest.json").read_text())["shards"][0])
    del sh["sha256"]
    got = check_shard(out, sh, [], (), decode_images=False)
    assert got["problems"] == [f"{sh['name']}: could not be checked (KeyError: 'sha256')"]
    assert (got["samples"], got["fields"]) == (0, None)
