"""``hodata verify`` catches a flipped byte, a truncated shard, a missing shard."""

import pytest

from conftest import one_line_error, run_hodata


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
    p = run_hodata("verify", tmp_path / "empty", check=1)
    assert "manifest.json: missing" in p.stdout
    p = run_hodata("verify", tmp_path / "nothing", check=2)
    assert "not a directory" in one_line_error(p)
