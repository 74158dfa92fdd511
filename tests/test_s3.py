"""Conversion into an S3-compatible server started here (moto, on 127.0.0.1): the same bytes
as a local conversion, resume after a kill, partitions from two "machines", verify and the
loader reading the bucket."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from helpers import run_hodata, sha256s

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """An S3 endpoint; credentials and endpoint only through the standard AWS variables."""
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "test",
           "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()
    fs = s3fs.S3FileSystem()
    fs.mkdir("bucket")
    yield fs
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


def _convert(dex_tree, out, *extra, check=0, staging=None):
    args = ["convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
            "--shard-size", "20", "--no-progress", *extra]
    if staging is not None:
        args += ["--staging", staging]
    return run_hodata(*args, check=check)


def _bucket_hashes(fs, prefix, tmp_path):
    import hashlib

    out = {}
    for p in fs.find(prefix):
        name = p[len(prefix) + 1:]
        if name.endswith("_stats.json") or name in ("README.md", "croissant.json") or name.startswith("_plan/"):
            continue
        out[name] = hashlib.sha256(fs.cat_file(p)).hexdigest()
    return out


@pytest.fixture(scope="module")
def local_ref(dex_tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "s0-val"
    _convert(dex_tree, out, "--workers", "2")
    return out


def _local_hashes(out):
    return {k: v for k, v in sha256s(out).items()
            if not (k.endswith("_stats.json") or k in ("README.md", "croissant.json") or k.startswith("_plan"))}


def test_conversion_to_s3_equals_the_local_one_and_reads_back(s3, dex_tree, local_ref, tmp_path):
    p = _convert(dex_tree, "s3://bucket/a", "--workers", "2", staging=tmp_path / "st")
    assert "s3://bucket/a" in p.stdout
    assert _bucket_hashes(s3, "bucket/a", tmp_path) == _local_hashes(local_ref)
    assert not list((tmp_path / "st").glob("*.tar"))  # shards leave the staging folder once uploaded
    p = run_hodata("verify", "s3://bucket/a", check=0)
    assert p.stdout.startswith("OK s3://bucket/a")
    s3.rm("bucket/a/README.md")
    run_hodata("card", "s3://bucket/a", check=0)  # written beside the shards
    s3.invalidate_cache()
    assert b"config_name: default" in s3.cat_file("bucket/a/README.md") and s3.exists("bucket/a/croissant.json")
    pytest.importorskip("torch")
    from hodata.stream import LoaderConfig, make_loader

    cfg = dict(mode="eval", batch_size=16, num_workers=0, crop_size=64, object_points=16)
    a = [k for b in make_loader(LoaderConfig(dirs=[local_ref], **cfg)) for k in b["key"]]
    b = [k for b in make_loader(LoaderConfig(dirs=["s3://bucket/a"], cache_dir=str(tmp_path / "c"), **cfg))
         for k in b["key"]]
    assert a == b and len(a) > 0


def test_kill_and_resume_and_partitions_on_two_machines(s3, dex_tree, local_ref, tmp_path):
    # killed while shards are being uploaded, resumed from another staging folder (another machine)
    cmd = [sys.executable, "-m", "hodata", "convert", "--dataset", "dexycb", "--root", str(dex_tree), "--split",
           "s0-val", "--out", "s3://bucket/k", "--shard-size", "20", "--no-progress", "--workers", "1",
           "--staging", str(tmp_path / "m1")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:
        s3.invalidate_cache()
        try:
            if len([p for p in s3.ls("bucket/k") if p.endswith("_stats.json")]) >= 2:
                break
        except FileNotFoundError:  # nothing there yet, or only the write probe, deleted between two calls
            pass
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    s3.invalidate_cache()
    assert not s3.exists("bucket/k/manifest.json")
    _convert(dex_tree, "s3://bucket/k", "--workers", "1", staging=tmp_path / "m2")
    assert _bucket_hashes(s3, "bucket/k", tmp_path) == _local_hashes(local_ref)
    # two machines, one partition each, sharing only the bucket
    p0 = _convert(dex_tree, "s3://bucket/p", "--partition", "0/2", staging=tmp_path / "pa")
    assert "partition 0/2 done" in p0.stdout
    s3.invalidate_cache()
    assert not s3.exists("bucket/p/manifest.json")
    _convert(dex_tree, "s3://bucket/p", "--partition", "1/2", staging=tmp_path / "pb")
    assert _bucket_hashes(s3, "bucket/p", tmp_path) == _local_hashes(local_ref)


def test_a_stale_staging_folder_never_blocks_the_bucket(s3, dex_tree, tmp_path):
    staging = tmp_path / "st"
    _convert(dex_tree, "s3://bucket/s1", "--shard-size", "30", staging=staging)  # leaves a plan in staging
    # another conversion into another (empty) prefix from the same staging folder: the bucket decides
    _convert(dex_tree, "s3://bucket/s2", "--shard-size", "40", staging=staging)
    s3.invalidate_cache()
    assert s3.exists("bucket/s2/manifest.json")
    assert json.loads(s3.cat_file("bucket/s2/manifest.json"))["shard_size"] == 40


def test_a_bucket_prefix_with_other_data_or_another_conversion_is_refused(s3, dex_tree, tmp_path):
    s3.pipe("bucket/theirs/data.csv", b"a,b\n")
    p = _convert(dex_tree, "s3://bucket/theirs", check=2, staging=tmp_path / "x")
    assert "not a hodata output" in p.stderr
    _convert(dex_tree, "s3://bucket/o", staging=tmp_path / "y")
    p = _convert(dex_tree, "s3://bucket/o", "--shard-size", "30", check=2, staging=tmp_path / "z")
    assert "holds a different conversion" in p.stderr and "shard_size" in p.stderr
    assert "AWS_SECRET" not in p.stderr and "AWS_ACCESS" not in p.stderr  # credentials never printed


def test_a_hodata_output_copied_into_a_prefix_without_its_plan_is_replaced_not_refused(s3, dex_tree, tmp_path):
    """A finished output copied into a bucket without its _plan folder (as a sync of the public
    files leaves it) is still recognised as a hodata output by its manifest: --overwrite
    replaces it, where a prefix of other data is refused."""
    _convert(dex_tree, "s3://bucket/copied", staging=tmp_path / "a")
    s3.rm("bucket/copied/_plan", recursive=True)
    s3.invalidate_cache()
    assert not s3.exists("bucket/copied/_plan") and s3.exists("bucket/copied/manifest.json")
    _convert(dex_tree, "s3://bucket/copied", "--shard-size", "30", "--overwrite", staging=tmp_path / "b")
    s3.invalidate_cache()
    assert json.loads(s3.cat_file("bucket/copied/manifest.json"))["shard_size"] == 30
    shards = sorted(p.rsplit("/", 1)[1] for p in s3.ls("bucket/copied") if p.endswith(".tar"))
    assert shards == [f"dexycb-s0-val-{i:06d}.tar" for i in range(6)]  # 160 samples in 30s: the old 8 of 20 gone


def test_a_destination_that_cannot_be_written_is_named_before_any_work(s3, dex_tree, tmp_path):
    staging = tmp_path / "staging"
    p = _convert(dex_tree, "s3://nosuchbucket/x", check=2, staging=staging)
    lines = [x for x in p.stderr.splitlines() if x.strip() and "warning:" not in x]  # the small tree's
    assert len(lines) == 1 and "s3://nosuchbucket/x" in lines[0] and "cannot write there" in lines[0], p.stderr
    assert not list(staging.glob("**/*.tar"))  # nothing converted first
    # a writable prefix: the probe leaves nothing behind
    _convert(dex_tree, "s3://bucket/probe-ok", staging=tmp_path / "ok")
    assert not any(n.endswith(".hodata-write-probe") for n in s3.find("bucket/probe-ok"))
