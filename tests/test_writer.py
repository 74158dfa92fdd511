"""Shard writer: byte-reproducible, worker-count independent, resumable after SIGKILL, partitionable."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest

from helpers import one_line_error, run_hodata
from helpers import manifest, shard_hashes


def _convert(tree, out, *extra):
    return run_hodata("convert", "--dataset", "dexycb", "--root", tree, "--split", "s0-train", "--out", out,
                      "--shard-size", "50", "--no-progress", *extra, check=0)


@pytest.fixture(scope="module")
def reference(dex_tree, tmp_path_factory):
    """One uninterrupted single-worker conversion: the bytes the other runs must reproduce (the
    tests only read it)."""
    ref = tmp_path_factory.mktemp("writer_ref") / "ref"
    _convert(dex_tree, ref, "--workers", "1")
    return ref


def test_two_runs_and_worker_counts_give_identical_bytes(dex_tree, reference, tmp_path):
    shutil.copytree(reference, tmp_path / "a")
    _convert(dex_tree, tmp_path / "b", "--workers", "2")
    ha, hb = shard_hashes(tmp_path / "a"), shard_hashes(tmp_path / "b")
    assert len(ha) == 13 and ha == hb
    assert manifest(tmp_path / "a")["shards"] == manifest(tmp_path / "b")["shards"]
    assert (tmp_path / "a" / "index.parquet").read_bytes() == (tmp_path / "b" / "index.parquet").read_bytes()
    _convert(dex_tree, tmp_path / "a", "--workers", "2", "--overwrite")
    assert shard_hashes(tmp_path / "a") == hb


def test_sigkill_then_resume_equals_uninterrupted(dex_tree, reference, tmp_path):
    ref = reference
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "hodata", "convert", "--dataset", "dexycb", "--root", str(dex_tree), "--split",
           "s0-train", "--out", str(out), "--shard-size", "50", "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("*_stats.json"))) < 3:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list(out.glob("*_stats.json")))
    assert 3 <= done_before < 13, "the kill should land mid-run"
    assert not (out / "manifest.json").exists()
    p = _convert(dex_tree, out, "--workers", "2")
    assert "13 shards" in p.stdout
    assert shard_hashes(out) == shard_hashes(ref)
    assert (out / "index.parquet").read_bytes() == (ref / "index.parquet").read_bytes()
    assert not list(out.glob(".*tmp*"))


def test_partitions_share_one_output(dex_tree, reference, tmp_path):
    ref, out = reference, tmp_path / "parts"
    p0 = _convert(dex_tree, out, "--partition", "0/2", "--workers", "1")
    assert "partition 0/2" in p0.stdout and not (out / "manifest.json").exists()
    assert len(list(out.glob("*.tar"))) == 7  # shards 0, 2, ..., 12
    _convert(dex_tree, out, "--partition", "1/2", "--workers", "1")
    assert shard_hashes(out) == shard_hashes(ref)
    assert manifest(out)["shards"] == manifest(ref)["shards"]


def test_resume_refuses_a_different_conversion(dex_tree, tmp_path):
    _convert(dex_tree, tmp_path, "--workers", "1")
    p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", tmp_path,
                   check=2)
    assert "different conversion" in one_line_error(p)


def test_index_is_in_plan_order(dex_tree, tmp_path):
    _convert(dex_tree, tmp_path, "--workers", "2")
    rows = pq.read_table(tmp_path / "index.parquet").to_pylist()
    assert [r["plan_index"] for r in rows] == list(range(len(rows)))
    assert [r["shard"] for r in rows] == [f"dexycb-s0-train-{i // 50:06d}.tar" for i in range(len(rows))]
    stats = json.loads((tmp_path / "dexycb-s0-train-000000_stats.json").read_text())
    assert stats["count"] == 50 and stats["rejected"] == 0


def test_overwrite_deletes_only_what_hodata_wrote(dex_tree, tmp_path):
    out = tmp_path / "o"
    _convert(dex_tree, out, "--workers", "2")
    user = {"backup.tar": b"mine", "draft.tmp.txt": b"draft", "my_stats.json": b"{}", ".notes.tmp1": b"n"}
    for n, data in user.items():
        (out / n).write_bytes(data)
    ref = shard_hashes(out)
    _convert(dex_tree, out, "--workers", "2", "--overwrite")
    assert all((out / n).read_bytes() == data for n, data in user.items())
    assert {k: v for k, v in shard_hashes(out).items() if k != "backup.tar"} == \
        {k: v for k, v in ref.items() if k != "backup.tar"}
    # another conversion over it with --overwrite: the old shards go, the user's files stay
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--no-progress", "--overwrite", check=0)
    assert not list(out.glob("dexycb-s0-train-*")) and all((out / n).is_file() for n in user)


def test_a_foreign_folder_and_an_output_inside_the_root_are_refused(dex_tree, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    files = {"backup.tar": b"x", "manifest.json": b'{"mine": true}', "my_stats.json": b"{}"}
    for n, data in files.items():
        (foreign / n).write_bytes(data)
    for extra in ((), ("--overwrite",)):
        p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", foreign,
                       "--no-progress", *extra, check=2)
        assert "not a hodata output" in one_line_error(p)
        assert {p.name: p.read_bytes() for p in foreign.iterdir()} == files
    for inside in (dex_tree, dex_tree / "out"):
        p = run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", inside,
                       "--no-progress", check=2)
        assert "inside the dataset root" in one_line_error(p)
    assert not (dex_tree / "out").exists()


def test_four_partitions_started_at_once_finish_as_one_run(dex_tree, reference, tmp_path):
    ref, out = reference, tmp_path / "parts"
    cmd = [sys.executable, "-m", "hodata", "convert", "--dataset", "dexycb", "--root", str(dex_tree), "--split",
           "s0-train", "--out", str(out), "--shard-size", "50", "--workers", "1", "--no-progress"]
    procs = []
    for k in range(4):  # as a job array starts them: a fraction of a second apart, all running together
        procs.append(subprocess.Popen(cmd + ["--partition", f"{k}/4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))
        time.sleep(0.4)
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    assert all(rc == 0 for _, _, rc in results), [e[-800:] for _, e, _ in results]
    assert shard_hashes(out) == shard_hashes(ref)
    assert (out / "index.parquet").read_bytes() == (ref / "index.parquet").read_bytes()
    m, mr = manifest(out), manifest(ref)
    assert m["shards"] == mr["shards"] and m["counts"] == mr["counts"]
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name]


def test_resume_with_any_byte_changing_option_is_refused_naming_it(dex_tree, tmp_path):
    out = tmp_path / "o"
    base = ["convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "minus-val", "--out", out,
            "--no-progress", "--workers", "1"]
    run_hodata(*base, "--shard-size", "4", "--partition", "0/2", check=0)
    before = {p.name: p.read_bytes() for p in out.glob("*.tar")}
    for extra, words in ((("--shard-size", "3"), "shard_size"), (("--with", "depth"), "extras"),
                         (("--image-format", "jpg"), "images.format"), (("--max-side", "320"), "images.max_side"),
                         (("--image-format", "jpg", "--jpeg-quality", "80"), "images.jpeg_quality"),
                         (("--name", "other"), "name"), (("--contact-mm", "12"), "contact_mm")):
        p = run_hodata(*base, "--shard-size", "4", *extra, check=2)
        line = one_line_error(p)
        assert "different conversion" in line and words in line, (extra, line)
    assert {p.name: p.read_bytes() for p in out.glob("*.tar")} == before  # nothing was written


def test_resume_leaves_finished_shards_untouched(dex_tree, tmp_path):
    out = tmp_path / "o"
    _convert(dex_tree, out, "--partition", "0/2", "--workers", "1")
    stat = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*.tar")}
    stat.update({p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*_stats.json")})
    time.sleep(0.05)
    _convert(dex_tree, out, "--workers", "2")
    now = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*")}
    assert stat and all(now[n] == v for n, v in stat.items())


def test_members_of_a_sample_are_written_in_sorted_order(dex_tree, tmp_path):
    import tarfile

    out = tmp_path / "o"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--with", "depth,seg", "--no-progress", "--shard-size", "40", check=0)
    for shard in sorted(out.glob("*.tar")):
        with tarfile.open(shard) as tf:
            names = tf.getnames()
        by_key = {}
        for n in names:
            by_key.setdefault(n.split(".")[0], []).append(n)
        for key, members in by_key.items():
            assert members == sorted(members), members
            assert len(members) >= 10
        # samples contiguous: the keys change monotonically along the archive
        keys = [n.split(".")[0] for n in names]
        assert [k for i, k in enumerate(keys) if i == 0 or k != keys[i - 1]] == list(by_key)


def test_a_full_disk_is_one_line_leaves_no_temp_files_and_resumes(dex_tree, reference, tmp_path, monkeypatch, capsys):
    import errno

    from hodata import cli, tario

    ref = reference
    out = tmp_path / "full"
    real = tario.ShardTarWriter.write_sample
    calls = {"n": 0}

    def write_until_full(self, key, fields):
        calls["n"] += 1
        if calls["n"] > 170:  # the device fills up in the fourth shard
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, key, fields)

    monkeypatch.setattr(tario.ShardTarWriter, "write_sample", write_until_full)
    args = ["convert", "--dataset", "dexycb", "--root", str(dex_tree), "--split", "s0-train", "--out", str(out),
            "--shard-size", "50", "--no-progress", "--workers", "1"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "no space left" in err[-1] and str(out) in err[-1] and "MB more" in err[-1], err
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name]
    assert len(list(out.glob("*_stats.json"))) == 3
    monkeypatch.setattr(tario.ShardTarWriter, "write_sample", real)
    assert cli.main(args) == 0
    assert shard_hashes(out) == shard_hashes(ref)


def test_temp_shards_of_dying_workers_are_swept_before_finalising(dex_tree, tmp_path, monkeypatch):
    """A run started the instant after a SIGKILL: the killed run's workers, still dying, write temp
    shards after the new run's first sweep. Simulated by a dead process's temp shard appearing
    while the shards are written; the finished output must not keep it."""
    from hodata.conversion import ConvertOptions, convert
    from hodata.conversion import run as run_mod
    from hodata.files import _host
    from hodata.sources.dexycb import DexYCB

    dying = subprocess.Popen([sys.executable, "-c", "pass"])
    dying.wait()  # its pid is now one of no living process
    out = tmp_path / "out"
    stray = out / f".dexycb-s0-val-000001.tar.tmp-{_host()}-{dying.pid}"
    real = run_mod.write_shard

    def write_and_leave_a_stray(job):
        result = real(job)
        stray.write_bytes(b"half a shard")
        return result

    monkeypatch.setattr(run_mod, "write_shard", write_and_leave_a_stray)
    convert(DexYCB(dex_tree), "s0-val", ConvertOptions(out=out, name="dexycb-s0-val", shard_size=100, workers=1,
                                                       progress=False))
    assert (out / "manifest.json").is_file() and not stray.exists()
