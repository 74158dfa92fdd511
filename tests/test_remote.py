"""Outputs read from a real HTTP server on 127.0.0.1 (read-only, some requests failing) exactly
as from the local folder, and the local shard cache."""

import functools
import http.server
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from helpers import convert_dexycb, run_hodata
from hodata.errors import UsageError

pytest.importorskip("aiohttp")  # fsspec's HTTP backend (hodata[http])


class _Handler(http.server.SimpleHTTPRequestHandler):
    fail_first: set = set()   # paths whose first GET answers 503
    seen: set = set()

    def log_message(self, *a):
        pass

    def do_GET(self):
        if self.path in self.fail_first and self.path not in self.seen:
            self.seen.add(self.path)
            self.send_error(503, "try again")
            return
        super().do_GET()


@pytest.fixture()
def server(tmp_path):
    """(root folder served, base URL); stops at the end of the test."""
    root = tmp_path / "www"
    root.mkdir()
    handler = functools.partial(_Handler, directory=str(root))
    _Handler.fail_first, _Handler.seen = set(), set()
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    yield root, f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture(scope="module")
def s0_val(dex_tree, tmp_path_factory):
    return convert_dexycb(dex_tree, "s0-val", tmp_path_factory.mktemp("remote") / "s0-val", "--shard-size", "40")


def _served(s0_val, server):
    root, base = server
    shutil.copytree(s0_val, root / "s0-val")
    return root / "s0-val", f"{base}/s0-val"


def test_eval_and_train_streams_over_http_equal_the_local_ones(s0_val, server, tmp_path):
    pytest.importorskip("torch")
    from hodata.stream import LoaderConfig, make_loader

    _, url = _served(s0_val, server)
    cache = tmp_path / "cache"
    for mode, extra in (("eval", {}), ("train", {"epoch_batches": 3, "shuffle_buffer": 8})):
        base = dict(mode=mode, batch_size=8, num_workers=0, crop_size=64, object_points=16, **extra)
        local = list(make_loader(LoaderConfig(dirs=[s0_val], **base)))
        remote_batches = list(make_loader(LoaderConfig(dirs=[url], cache_dir=str(cache), **base)))
        assert [b["key"] for b in remote_batches] == [b["key"] for b in local]
        for a, b in zip(local, remote_batches):
            assert np.array_equal(a["image"].numpy(), b["image"].numpy())
            assert np.array_equal(a["joints3d"].numpy(), b["joints3d"].numpy())
    assert any(cache.iterdir())  # shards came through the cache
    # train mode without a cache: shards streamed sequentially (replacement sampling: epoch
    # sampling reads by offset and refuses to run without one), the same stream, nothing on disk
    base = dict(mode="train", batch_size=8, num_workers=0, crop_size=64, object_points=16, epoch_batches=3,
                shuffle_buffer=8, sampling="replacement")
    with pytest.raises(UsageError, match="shard cache"):
        make_loader(LoaderConfig(dirs=[url], cache_dir="off", **{**base, "sampling": "epoch"}))
    local = [b["key"] for b in make_loader(LoaderConfig(dirs=[s0_val], **base))]
    streamed = make_loader(LoaderConfig(dirs=[url], cache_dir="off", **base))
    assert all(o.cache is None for o in streamed.outputs)
    assert [b["key"] for b in streamed] == local


def test_verify_and_stats_over_http_with_failing_requests(s0_val, server, tmp_path):
    from hodata import remote
    from hodata.verify import verify

    served, url = _served(s0_val, server)
    shards = sorted(p.name for p in served.glob("*.tar"))
    _Handler.fail_first = {f"/s0-val/{n}" for n in shards} | {"/s0-val/manifest.json"}
    before = remote.Stats.retries
    rep = verify(url)
    assert rep.ok, rep.lines()
    assert rep.samples == len(__import__("pyarrow.parquet").parquet.read_table(s0_val / "index.parquet"))
    assert remote.Stats.retries - before >= len(shards)  # every first request failed, every retry worked
    p = run_hodata("stats", url, "--out", tmp_path / "report", check=0)
    assert "samples" in p.stdout and (tmp_path / "report" / "report.html").is_file()
    run_hodata("inspect", url, "--index", "0", "--out", tmp_path / "one.png", check=0)
    assert (tmp_path / "one.png").stat().st_size > 1000
    p = run_hodata("eval", "dexycb", "--split-dir", url, "--results", tmp_path / "none.txt", "--out", tmp_path / "e")
    assert p.returncode == 2 and "none.txt" in p.stderr  # the split was read over HTTP; the results file is missing
    # an output that is not there is named by its URL, not by the local mirror verify reads it into
    rep = verify(url + "-gone")
    assert not rep.ok and rep.problems[0].startswith(url + "-gone/manifest.json: missing"), rep.problems
    # a shard that is gone: reported like a missing local shard, nothing hangs
    (served / shards[0]).unlink()
    rep = verify(url)
    assert not rep.ok and any(f"{shards[0]}: missing" in line for line in rep.problems)


def test_a_permanently_missing_shard_is_skipped_in_training(s0_val, server, tmp_path):
    pytest.importorskip("torch")
    from hodata.stream import LoaderConfig, make_loader

    served, url = _served(s0_val, server)
    gone = sorted(served.glob("*.tar"))[0]
    gone.unlink()
    loader = make_loader(LoaderConfig(dirs=[url], batch_size=4, num_workers=0, epoch_batches=6, shuffle_buffer=4,
                                      crop_size=64, object_points=16, cache_dir=str(tmp_path / "c")))
    batches = list(loader)
    assert len(batches) == 6 and loader.bad_samples > 0
    assert not any(k for b in batches for k in b["key"] if k in {"x"})


def test_the_loader_passes_its_cache_folder_and_limit_to_the_cache(s0_val, server, tmp_path):
    pytest.importorskip("torch")
    from hodata.stream import LoaderConfig, make_loader

    _, url = _served(s0_val, server)
    base = dict(batch_size=8, num_workers=0, crop_size=32, object_points=4)
    loader = make_loader(LoaderConfig(dirs=[url], mode="eval", cache_dir=str(tmp_path / "c"), cache_bytes=12345, **base))
    cache = loader.outputs[0].cache
    assert cache.max_bytes == 12345 and cache.dir == tmp_path / "c"
    # 0 in train mode with replacement sampling: streamed, no cache at all
    streamed = make_loader(LoaderConfig(dirs=[url], mode="train", cache_dir=str(tmp_path / "c"), cache_bytes=0,
                                        sampling="replacement", epoch_batches=1, shuffle_buffer=8, **base))
    assert all(o.cache is None for o in streamed.outputs)

def test_cache_fills_atomically_and_evicts_least_recently_used(server, tmp_path):
    import os
    import time

    from hodata.remote import ShardCache

    root, base = server
    for i in range(4):
        (root / f"f{i}.bin").write_bytes(bytes([i]) * 1000)
    cache = ShardCache(tmp_path / "c", max_bytes=2500)
    f0, f1 = cache.fetch(f"{base}/f0.bin"), cache.fetch(f"{base}/f1.bin")
    assert f0.read_bytes() == bytes([0]) * 1000
    now = time.time()
    os.utime(f0, (now - 20, now - 20))
    os.utime(f1, (now - 10, now - 10))
    assert cache.fetch(f"{base}/f0.bin") == f0  # a hit: no download, and f0 is now the most recent
    f2 = cache.fetch(f"{base}/f2.bin")  # 3,000 bytes > 2,500: the least recently used (f1) goes
    assert f0.is_file() and f2.is_file() and not f1.exists()
    assert not any("tmp" in p.name for p in (tmp_path / "c").iterdir())
    # a new version of a file (another sha256) is another cache entry, never the stale one
    assert cache.fetch(f"{base}/f3.bin", "v2") != cache.fetch(f"{base}/f3.bin")


def _fetch_all(args):
    from hodata.remote import ShardCache

    cache_dir, urls = args
    cache = ShardCache(cache_dir, max_bytes=10 ** 9)
    return [cache.fetch(u).read_bytes() for u in urls]


def test_several_processes_share_one_cache(server, tmp_path):
    import multiprocessing as mp

    root, base = server
    for i in range(6):
        (root / f"s{i}.tar").write_bytes(bytes([i]) * 200_000)
    urls = [f"{base}/s{i}.tar" for i in range(6)]
    with mp.get_context("fork").Pool(4) as pool:  # four "workers" of one node, the same shards at once
        results = pool.map(_fetch_all, [(str(tmp_path / "c"), urls)] * 4)
    for got in results:
        assert got == [bytes([i]) * 200_000 for i in range(6)]
    names = {p.name for p in (tmp_path / "c").iterdir()} - {".lock"}
    assert len(names) == 6 and all(n.endswith(".tar") and not n.startswith(".") for n in names)  # no half files


def test_an_unreachable_server_is_one_line_and_exit_2(tmp_path):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = run_hodata("verify", f"http://127.0.0.1:{port}/out")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith("hodata: error:")]
    assert len(errors) == 1 and "failed after 5 attempts" in errors[0]


def test_a_reconverted_remote_output_is_not_read_from_the_old_cached_shards(dex_tree, s0_val, server, tmp_path):
    """The same URL, the same shard names, new contents (converted again with other image
    options): the cache holds the first conversion's shards, and the loader must read the new
    ones (the cache name carries each shard's sha256 from the manifest)."""
    pytest.importorskip("torch")
    from hodata.stream import LoaderConfig, make_loader

    root, url = _served(s0_val, server)
    cache = tmp_path / "cache"
    base = dict(mode="eval", batch_size=8, num_workers=0, crop_size=64, object_points=16)
    first = list(make_loader(LoaderConfig(dirs=[url], cache_dir=str(cache), **base)))
    again = convert_dexycb(dex_tree, "s0-val", tmp_path / "again", "--shard-size", "40", "--max-side", "320")
    shutil.rmtree(root)
    shutil.copytree(again, root)
    new_local = list(make_loader(LoaderConfig(dirs=[again], **base)))
    new_remote = list(make_loader(LoaderConfig(dirs=[url], cache_dir=str(cache), **base)))
    assert [b["key"] for b in new_remote] == [b["key"] for b in first]
    assert all(np.array_equal(a["image"].numpy(), b["image"].numpy()) for a, b in zip(new_local, new_remote))
    assert not all(np.array_equal(a["image"].numpy(), b["image"].numpy()) for a, b in zip(first, new_remote))


def test_browse_reads_a_remote_output_through_the_cache(s0_val, server, tmp_path):
    from hodata import browse

    _, url = _served(s0_val, server)
    local = browse.build_site([s0_val], tmp_path / "local", samples=3)
    remote_site = browse.build_site([url], tmp_path / "remote", samples=3)
    assert local["rows"] == remote_site["rows"] and local["views"] == remote_site["views"] == 3
    for f in sorted((tmp_path / "local").rglob("*")):
        if f.is_file():
            assert (tmp_path / "remote" / f.relative_to(tmp_path / "local")).read_bytes() == f.read_bytes(), f.name


def test_commands_on_a_remote_output_leave_nothing_in_the_temporary_directory(s0_val, server, tmp_path):
    """The small files a command fetches (and, with HODATA_CACHE=off, its shards) go to folders of
    its own that it removes when it ends: a run per command, on one temporary directory."""
    import os

    _, url = _served(s0_val, server)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp), HODATA_CACHE="off")
    for args in (["stats", url, "--out", tmp_path / "report"], ["verify", url],
                 ["inspect", url, "--index", "0", "--out", tmp_path / "one.png"]):
        run_hodata(*args, check=0, env=env)
        assert sorted(x.name for x in tmp.iterdir()) == [], args
    assert (tmp_path / "report" / "report.html").is_file() and (tmp_path / "one.png").is_file()
