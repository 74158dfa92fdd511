"""Shard writer: byte-reproducible, worker-count independent, resumable after SIGKILL, partitionable."""

import json
import os
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq

from conftest import one_line_error, run_hodata
from helpers import manifest, shard_hashes


def _convert(tree, out, *extra):
    return run_hodata("convert", "--dataset", "dexycb", "--root", tree, "--split", "s0-train", "--out", out,
                      "--shard-size", "50", "--no-progress", *extra, check=0)


def test_two_runs_and_worker_counts_give_identical_bytes(dex_tree, tmp_path):
    _convert(dex_tree, tmp_path / "a", "--workers", "1")
    _convert(dex_tree, tmp_path / "b", "--workers", "2")
    ha, hb = shard_hashes(tmp_path / "a"), shard_hashes(tmp_path / "b")
    assert len(ha) == 13 and ha == hb
    assert manifest(tmp_path / "a")["shards"] == manifest(tmp_path / "b")["shards"]
    assert (tmp_path / "a" / "index.parquet").read_bytes() == (tmp_path / "b" / "index.parquet").read_bytes()
    _convert(dex_tree, tmp_path / "a", "--workers", "2", "--overwrite")
    assert shard_hashes(tmp_path / "a") == hb


def test_sigkill_then_resume_equals_uninterrupted(dex_tree, tmp_path):
    ref = tmp_path / "ref"
    _convert(dex_tree, ref, "--workers", "1")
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


def test_partitions_share_one_output(dex_tree, tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "parts"
    _convert(dex_tree, ref, "--workers", "2")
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
