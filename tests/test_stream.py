"""The streaming loader: crop geometry, exact evaluation, determinism and resumption, equal
batches per rank, DDP on CPU, mixing, bad input, and a few training steps of a toy model."""

import json
import shutil
from pathlib import Path
from urllib.parse import unquote

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch")

from helpers import run_hodata  # noqa: E402
from hodata import schema  # noqa: E402
from hodata.errors import UsageError  # noqa: E402
from hodata.stream import LoaderConfig, make_loader, process, to_device  # noqa: E402


@pytest.fixture(scope="module")
def outs(dex_tree, tmp_path_factory):
    base = tmp_path_factory.mktemp("stream")
    for split in ("s0-val", "minus-val"):
        run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", split, "--out", base / split,
                   "--shard-size", "20", "--workers", "2", "--no-progress", check=0)
    return base


def _gradient_sample(rng, fmt=".png", depth=0.5, texture=False):
    """An image whose colour encodes the pixel position (or, with ``texture``, sharp colour noise
    that any misplaced or wrongly decoded pixel shows), with a hand ``depth`` m in front."""
    w, h = 640, 480
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    img = np.dstack([u * 255.0 / (w - 1), v * 255.0 / (h - 1), np.full((h, w), 128.0)]).round().astype(np.uint8)
    if texture:
        img = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    png = cv2.imencode(fmt, img, [cv2.IMWRITE_JPEG_QUALITY, 100] if fmt == ".jpg" else [])[1].tobytes()
    K = np.array([[600.0, 0, 321.0], [0, 590.0, 238.0], [0, 0, 1]])  # fx != fy on purpose
    j3 = rng.normal(0, 0.03, (21, 3)) + [0.02, -0.01, depth]
    q = j3 @ K.T
    return schema.make_sample(key="t_0", dataset="t", image=png, ids={}, side="right",
                              arrays={"intrinsics": K, "joints3d": j3, "joints2d": q[:, :2] / q[:, 2:]})


def test_crop_moves_image_and_targets_together():
    rng = np.random.default_rng(0)
    s = _gradient_sample(rng)
    uv0 = s.arrays["joints2d"].astype(np.float64)
    for trial in range(5):
        cfg = LoaderConfig(dirs=[], color_jitter=())
        out = process(s, None, cfg, np.random.default_rng(trial), np.random.default_rng(1))
        j3, K, j2 = out["joints3d"].astype(np.float64), out["K"].astype(np.float64), out["joints2d"].astype(np.float64)
        q = j3 @ K.T
        np.testing.assert_allclose(q[:, :2] / q[:, 2:], j2, atol=1e-3)
        R = out["crop_rotation"].astype(np.float64)
        np.testing.assert_allclose(j3, s.arrays["joints3d"] @ R.T, atol=1e-6)
        np.testing.assert_allclose(out["joints3d_rel"][0], 0, atol=1e-7)
        img = out["image"].transpose(1, 2, 0).astype(float)  # uint8 RGB (the loader makes it float - 0.5)
        for (x, y), (u, v) in zip(j2, uv0):
            if 2 <= x < 254 and 2 <= y < 254:
                px = img[int(round(y)), int(round(x))]
                # The BGR source had B = u, G = v; after BGR->RGB the blue channel is index 2.
                assert abs(px[2] * 639 / 255 - u) < 4 and abs(px[1] * 479 / 255 - v) < 4


def test_left_hands_are_mirrored_consistently():
    rng = np.random.default_rng(1)
    s = _gradient_sample(rng)
    s.side = "left"
    cfg = LoaderConfig(dirs=[], color_jitter=(), flip_left=True)
    plain = process(s, None, LoaderConfig(dirs=[], color_jitter=(), flip_left=False), None, np.random.default_rng(1))
    out = process(s, None, cfg, None, np.random.default_rng(1))
    assert out["side"] == "right" and out["flipped"] == 1.0 and plain["flipped"] == 0.0
    np.testing.assert_allclose(out["joints3d"], plain["joints3d"] * [-1, 1, 1], atol=1e-7)
    np.testing.assert_array_equal(out["image"], plain["image"][:, :, ::-1])
    q = out["joints3d"].astype(np.float64) @ out["K"].astype(np.float64).T
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], out["joints2d"], atol=1e-3)
    np.testing.assert_allclose(out["joints2d"][:, 0], 255 - plain["joints2d"][:, 0], atol=1e-3)


def _keys(batches):
    return [k for b in batches for k in b["key"]]


@pytest.mark.parametrize("workers", [0, 2])
def test_eval_pass_is_exact_for_one_and_two_ranks(outs, workers):
    index = [r["key"] for d in ("s0-val", "minus-val")
             for r in pq.read_table(outs / d / "index.parquet", columns=["key"]).to_pylist()]
    for world in (1, 2):
        per_rank = []
        for rank in range(world):
            cfg = LoaderConfig(dirs=[outs / "s0-val", outs / "minus-val"], mode="eval", batch_size=7,
                               num_workers=workers, rank=rank, world_size=world)
            per_rank.append(_keys(make_loader(cfg)))
        assert sum(per_rank, []) == index  # all, once, in index order
        assert abs(len(per_rank[0]) - len(per_rank[-1])) <= 1


def test_training_stream_resumes_exactly_and_ranks_get_equal_batches(outs):
    def cfg(**kw):
        base = dict(dirs=[outs / "s0-val"], batch_size=4, num_workers=2, epoch_batches=6, shuffle_buffer=16, seed=3)
        base.update(kw)
        return LoaderConfig(**base)

    full = list(make_loader(cfg()))
    again = list(make_loader(cfg()))
    assert _keys(full) == _keys(again)
    assert all(torch.equal(a["image"], b["image"]) for a, b in zip(full, again))
    resumed = list(make_loader(cfg(start_step=3, epoch_batches=3)))
    assert _keys(resumed) == _keys(full[3:])
    assert all(torch.equal(a["joints3d"], b["joints3d"]) for a, b in zip(resumed, full[3:]))
    counts = [len(list(make_loader(cfg(rank=r, world_size=3, epoch_batches=None)))) for r in range(3)]
    assert len(set(counts)) == 1 and counts[0] == 160 // (4 * 3)
    other = list(make_loader(cfg(seed=4)))
    assert _keys(other) != _keys(full)


def test_mixing_weights(outs):
    minus = {r["key"] for r in pq.read_table(outs / "minus-val" / "index.parquet", columns=["key"]).to_pylist()}
    cfg = LoaderConfig(dirs=[outs / "s0-val", outs / "minus-val"], weights=[0, 1], batch_size=4, num_workers=0,
                       epoch_batches=3, shuffle_buffer=8)
    assert set(_keys(make_loader(cfg))) <= minus
    cfg.weights = [1, 0]
    cfg.dirs = [outs / "minus-val", outs / "s0-val"]
    assert set(_keys(make_loader(cfg))) <= minus


def test_bad_outputs_and_corrupt_shards(outs, tmp_path):
    with pytest.raises(UsageError, match="no manifest"):
        make_loader(LoaderConfig(dirs=[tmp_path]))
    bad = tmp_path / "old"
    shutil.copytree(outs / "minus-val", bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["schema_version"] = 0
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(UsageError, match="schema version"):
        make_loader(LoaderConfig(dirs=[bad]))
    broken = tmp_path / "broken"
    shutil.copytree(outs / "s0-val", broken)
    for shard in sorted(broken.glob("*.tar"))[:4]:  # half the shards lose their last two thirds
        data = shard.read_bytes()
        shard.write_bytes(data[: len(data) // 3])
    loader = make_loader(LoaderConfig(dirs=[broken], batch_size=4, num_workers=0, epoch_batches=20, shuffle_buffer=4))
    batches = list(loader)
    assert len(batches) == 20 and loader.bad_samples > 0  # counted, the epoch went on
    ev = make_loader(LoaderConfig(dirs=[broken], mode="eval", batch_size=8, num_workers=0))
    seen = _keys(list(ev))
    assert 80 < len(seen) < 160 and ev.bad_samples == 160 - len(seen)


class _Toy(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 8, 5, stride=4)
        self.head = torch.nn.Linear(8, 63)

    def forward(self, x):
        return self.head(self.conv(x).mean((2, 3))).view(-1, 21, 3)


def _train(loader, model, opt, steps):
    losses = []
    for i, b in enumerate(loader):
        b = to_device(b, "cpu")
        pred = model(b["image"])
        m = b["has_hand3d"][:, None, None]
        loss = ((pred - 10 * b["joints3d_rel"]) ** 2 * m).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if i + 1 == steps:
            break
    return losses


def test_toy_model_trains_single_process(outs):
    torch.manual_seed(0)
    model = _Toy()
    opt = torch.optim.Adam(model.parameters(), 1e-2)
    loader = make_loader(LoaderConfig(dirs=[outs / "s0-val"], batch_size=8, num_workers=1, epoch_batches=8,
                                      shuffle_buffer=16))
    losses = _train(loader, model, opt, 8)
    assert len(losses) == 8 and all(np.isfinite(losses))


def _ddp_worker(rank, world, out_dir, port, result_dir):
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    model = torch.nn.parallel.DistributedDataParallel(_Toy())
    opt = torch.optim.SGD(model.parameters(), 1e-3)
    loader = make_loader(LoaderConfig(dirs=[out_dir], batch_size=4, num_workers=1, shuffle_buffer=8))
    losses = _train(loader, model, opt, len(loader))
    ev = make_loader(LoaderConfig(dirs=[out_dir], mode="eval", batch_size=8, num_workers=0))
    keys = _keys(list(ev))
    gathered = [None] * world
    torch.distributed.all_gather_object(gathered, keys)
    w = [p.detach().clone() for p in model.parameters()]
    (result_dir / f"rank{rank}.json").write_text(json.dumps({
        "steps": len(losses), "keys": sum(gathered, []), "param0": float(w[0].sum())}))
    torch.distributed.destroy_process_group()


def test_ddp_two_processes_on_cpu(outs, tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.spawn(_ddp_worker, args=(2, outs / "minus-val", port, tmp_path), nprocs=2, join=True)
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["steps"] == r1["steps"] > 0
    assert r0["param0"] == pytest.approx(r1["param0"])  # DDP kept the replicas in sync
    index = [r["key"] for r in pq.read_table(outs / "minus-val" / "index.parquet", columns=["key"]).to_pylist()]
    assert r0["keys"] == index


def test_stream_is_the_same_in_a_new_process(outs):
    import subprocess
    import sys

    code = ("import json,sys; from hodata.stream import LoaderConfig, make_loader; "
            f"L = make_loader(LoaderConfig(dirs=[{str(outs / 's0-val')!r}], batch_size=4, num_workers=2, "
            "epoch_batches=3, shuffle_buffer=8, seed=11)); print(json.dumps([k for b in L for k in b['key']]))")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={**__import__("os").environ, "PYTHONHASHSEED": str(seed)}).stdout
            for seed in (1, 2)]
    assert runs[0] == runs[1] and len(json.loads(runs[0])) == 12


def _unusable_copies(outs, tmp_path):
    """Two damaged copies of minus-val: every shard unreadable, and every sample undecodable."""
    dead = tmp_path / "dead"
    shutil.copytree(outs / "minus-val", dead)
    for shard in dead.glob("*.tar"):
        shard.write_bytes(b"\x00" * 100)
    garbled = tmp_path / "garbled"
    shutil.copytree(outs / "minus-val", garbled)
    import tarfile

    for shard in garbled.glob("*.tar"):  # valid tars whose meta.json members are not JSON
        members = []
        with tarfile.open(shard) as tf:
            for m in tf.getmembers():
                data = tf.extractfile(m).read()
                members.append((m, b"{not json" if m.name.endswith(".meta.json") else data))
        with tarfile.open(shard, "w", format=tarfile.USTAR_FORMAT) as tf:
            for m, data in members:
                import io

                m.size = len(data)
                tf.addfile(m, io.BytesIO(data))
    return dead, garbled


@pytest.mark.parametrize("workers", [0, 2])
def test_a_loader_that_cannot_make_a_batch_raises_instead_of_spinning(outs, tmp_path, workers):
    dead, garbled = _unusable_copies(outs, tmp_path)
    for bad in (dead, garbled):
        for dirs in ([bad], [outs / "s0-val", bad]):  # alone, and mixed with a good output
            loader = make_loader(LoaderConfig(dirs=dirs, batch_size=4, num_workers=workers, epoch_batches=10 ** 6,
                                              shuffle_buffer=4, weights=[1.0] * len(dirs)))
            with pytest.raises(Exception, match=str(bad.name)) as e:
                for _ in loader:
                    pass
            assert "no readable sample" in str(e.value) or "could not be decoded" in str(e.value)
        ev = make_loader(LoaderConfig(dirs=[bad], mode="eval", batch_size=4, num_workers=workers))
        with pytest.raises(UsageError, match="could not be read or decoded"):
            list(ev)


@pytest.mark.parametrize("depth, crop_size", [(0.3, 256), (0.5, 64), (0.5, 32)])
def test_reduced_jpeg_decoding_keeps_the_crop_exact(depth, crop_size):
    """A crop that shrinks the 640x480 JPEG by 2x or more (a near hand, or a small crop) is
    decoded at 1/2, 1/4 or 1/8 scale. The crop must still show, at every projected joint, the
    pixel position the colour encodes (to within the colour quantisation and one crop pixel), and
    equal the full-decode crop up to the resampling difference; the targets do not change."""
    from hodata.stream import decode_for_crop

    rng = np.random.default_rng(3)
    s = _gradient_sample(rng, ".jpg", depth)
    uv0 = s.arrays["joints2d"].astype(np.float64)
    from hodata.stream import crop_transform

    cfg = LoaderConfig(dirs=[], color_jitter=(), rotation=0.3, crop_size=crop_size)
    A, _, _ = crop_transform(s, cfg, np.random.default_rng(0))
    img, _ = decode_for_crop(s.image, A)
    scale = float(np.sqrt(abs(np.linalg.det(A[:, :2]))))
    r = 640 // img.shape[1]
    assert r >= 2 and scale * r <= 1 < scale * 2 * r or r == 8  # the largest factor that fits
    out = process(s, None, cfg, np.random.default_rng(0), np.random.default_rng(1))
    full = process(s, None, LoaderConfig(dirs=[], color_jitter=(), rotation=0.3, crop_size=crop_size,
                                         reduced_decode=False), np.random.default_rng(0), np.random.default_rng(1))
    for k in ("K", "joints2d", "joints3d"):
        np.testing.assert_array_equal(out[k], full[k])  # targets do not depend on the decode
    q = out["joints3d"].astype(np.float64) @ out["K"].astype(np.float64).T
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], out["joints2d"], atol=0.05)
    crop = out["image"].transpose(1, 2, 0).astype(float)
    errs = []
    for (x, y), (u, v) in zip(out["joints2d"].astype(np.float64), uv0):
        if 2 <= x < crop_size - 2 and 2 <= y < crop_size - 2:
            px = crop[int(round(y)), int(round(x))]
            errs.append((abs(px[2] * 639 / 255 - u), abs(px[1] * 479 / 255 - v)))
    # rounding to the nearest crop pixel moves up to 0.5/scale source pixels; colours quantise 2.5 px
    assert errs and np.max(errs) < 0.75 / scale + 2.6, (np.max(errs), scale)
    assert np.abs(out["image"].astype(float) - full["image"].astype(float)).mean() < 1.5
    # No bias: over every crop pixel that maps inside the image, the encoded source position
    # equals the inverse crop affine of the pixel to within a quarter pixel on average (a wrong
    # reduced-pixel centre would shift it by 0.5-3.5 px).
    Ainv = np.linalg.inv(np.vstack([A, [0, 0, 1]]))
    ys, xs = np.mgrid[0:crop_size, 0:crop_size]
    src = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]) .T @ Ainv.T
    inside = (src[:, 0] > 8) & (src[:, 0] < 631) & (src[:, 1] > 8) & (src[:, 1] < 471)
    enc_u = crop[..., 2].ravel()[inside] * 639 / 255
    enc_v = crop[..., 1].ravel()[inside] * 479 / 255
    assert inside.sum() > 100
    assert abs(np.mean(enc_u - src[inside, 0])) < 0.25 and abs(np.mean(enc_v - src[inside, 1])) < 0.25


@pytest.mark.parametrize("depth, crop_size, jitter", [(0.6, 256, 0.2), (0.3, 256, 0.2), (0.5, 64, 0.2), (0.6, 256, 1.5)])
def test_region_decoding_gives_the_full_decodes_crop(depth, crop_size, jitter):
    """Decoding only the crop's source rectangle of the JPEG (alone, and with a reduced scale)
    gives the crop of the full decode: the same targets, the same pixels up to the warp's own
    float rounding of a shifted origin (one level, on a few pixels). jitter 1.5 moves the crop
    across the image's edges, so the rectangle is clipped there."""
    from test_images import _require_region_decoder

    _require_region_decoder()
    rng = np.random.default_rng(5)
    s = _gradient_sample(rng, ".jpg", depth, texture=True)
    for trial in range(6):
        kw = dict(dirs=[], color_jitter=(), rotation=0.5, crop_size=crop_size, center_jitter=jitter)
        out = process(s, None, LoaderConfig(**kw), np.random.default_rng(trial), np.random.default_rng(1))
        full = process(s, None, LoaderConfig(**kw, region_decode=False), np.random.default_rng(trial),
                       np.random.default_rng(1))
        for k in ("K", "joints2d", "joints3d"):
            np.testing.assert_array_equal(out[k], full[k])
        d = np.abs(out["image"].astype(int) - full["image"].astype(int))
        assert d.max() <= 1 and (d > 0).mean() < 1e-3, (d.max(), (d > 0).mean())
        assert (full["image"] > 0).any()


def test_the_four_channel_warp_gives_the_three_channel_crop():
    """render_crop decodes a region as BGRX and warps four channels (the faster warp). Its crop
    must be the one the plain chain gives: the region as BGR, OpenCV's 3-channel warp, then the
    jitter, the mirror and RGB planes done by numpy. Bit for bit, with and without the jitter
    and the mirror, at both reduced and full scale."""
    from test_images import _require_region_decoder

    from hodata import crops

    _require_region_decoder()
    rng = np.random.default_rng(11)
    s = _gradient_sample(rng, ".jpg", 0.6, texture=True)
    checked = 0
    for trial in range(8):
        jitter = (0.3, 0.3, 0.3, 0.05) if trial % 2 else ()
        cfg = LoaderConfig(dirs=[], color_jitter=jitter, rotation=0.5, crop_size=64 if trial < 4 else 256,
                           center_jitter=0.3, flip_left=True)
        plan = crops.crop_plan(s, cfg, np.random.default_rng(trial))
        plan["flipped"] = trial in (2, 3, 6, 7)
        got = crops.render_crop(s, plan, cfg)["image"]
        img, A = crops.decode_for_crop(s.image, plan["A"], cfg.reduced_decode, cfg.crop_size, (s.width, s.height))
        assert img.shape[2] == 3
        ref = cv2.warpAffine(img, A, (cfg.crop_size,) * 2, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        ref = ref[..., ::-1]  # RGB
        if plan["jitter"] is not None:
            ref = crops.color_jitter(np.ascontiguousarray(ref), plan["jitter"])
        if plan["flipped"]:
            ref = ref[:, ::-1]
        np.testing.assert_array_equal(got, ref.transpose(2, 0, 1), err_msg=f"trial {trial}")
        checked += (got > 0).any()
    assert checked == 8


def test_decode_sample_with_plain_webdataset_and_wids(dex_tree, tmp_path):
    """Read an output with depth and segmentation through webdataset and wids, decode with
    hodata.decoders.decode_sample, and compare with independent readings of the source files."""
    import webdataset as wds

    from hodata.decoders import decode_sample
    from hodata.output import Output

    out = tmp_path / "o"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--with", "depth,seg", "--shard-size", "40", "--no-progress", check=0)
    o = Output.open(out)
    urls = [str(p) for p, _ in o.shards]
    ds = wds.WebDataset(urls, shardshuffle=False, empty_check=False).map(decode_sample)
    got = list(ds)
    assert [g["__key__"] for g in got] == o.index(["key"]).column("key").to_pylist()
    g = got[0]
    subject, seq, serial, frame = g["meta"]["ids"]["subject"], g["meta"]["ids"]["sequence"], \
        g["meta"]["ids"]["serial"], g["meta"]["ids"]["frame"]
    cam = dex_tree / subject / seq / serial
    src_rgb = cv2.imread(str(cam / f"color_{frame:06d}.jpg"), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(g["image"], src_rgb)
    src_depth = cv2.imread(str(cam / f"aligned_depth_to_color_{frame:06d}.png"), cv2.IMREAD_UNCHANGED)
    assert g["depth"].dtype == np.uint16 and g["depth"].ndim == 2 and g["depth"].max() > 255
    np.testing.assert_array_equal(g["depth"], src_depth)
    assert g["seg"].dtype == np.uint8 and g["seg"].ndim == 2
    assert g["joints3d"].shape == (21, 3) and g["intrinsics"].shape == (3, 3)
    import wids

    # As docs/reading.md says: the index file, and the shards read where they are (wids' default
    # would copy every shard it touches into /tmp/_wids_cache first).
    before = sorted(out.iterdir())
    wd = wids.ShardListDataset(str(out / "shardindex.json"), transformations=[], localname=lambda url: url)
    assert len(wd) == len(got)
    for i in (0, len(got) - 1):
        w = decode_sample(wd[i])
        assert w["__key__"] == got[i]["__key__"]
        np.testing.assert_array_equal(w["depth"], got[i]["depth"])
        np.testing.assert_array_equal(w["joints3d"], got[i]["joints3d"])
    copies = Path("/tmp/_wids_cache")
    assert not (copies.is_dir() and any(str(tmp_path) in unquote(c.name) for c in copies.iterdir()))
    assert sorted(out.iterdir()) == before  # nothing (a lock file) left in the output


def test_batches_keep_the_documented_contract(outs):
    """Every key of a train and an eval batch is declared in hodata.batch.Batch, with the
    documented shape and dtype; nothing is NaN."""
    from hodata.batch import MASK_KEYS, STRING_KEYS, Batch

    B, S, P = 4, 64, 50
    shapes = {"image": (B, 3, S, S), "K": (B, 3, 3), "crop_rotation": (B, 3, 3), "joints3d": (B, 21, 3),
              "joints3d_rel": (B, 21, 3), "root3d": (B, 3), "joints2d": (B, 21, 2), "hand_verts": (B, 778, 3),
              "obj_points": (B, P, 3), "mano_pose": (B, 48), "mano_betas": (B, 10), "mano_trans": (B, 3),
              "mano_to_cam": (B, 4, 4), "flipped": (B,), "index": (B,), "bad_samples": (),
              **{k: (B,) for k in MASK_KEYS}}
    assert set(shapes) | set(STRING_KEYS) == set(Batch.__annotations__)
    base = dict(dirs=[outs / "s0-val"], batch_size=B, crop_size=S, object_points=P, num_workers=0)
    train = next(iter(make_loader(LoaderConfig(**base, epoch_batches=1, shuffle_buffer=4))))
    ev = next(iter(make_loader(LoaderConfig(**base, mode="eval"))))
    assert set(ev) == set(Batch.__annotations__) and set(train) == set(Batch.__annotations__) - {"index"}
    for batch in (train, ev):
        for k, v in batch.items():
            if k in STRING_KEYS:
                assert isinstance(v, list) and len(v) == B and all(isinstance(x, str) for x in v), k
                continue
            assert tuple(v.shape) == shapes[k], k
            assert v.dtype == {"image": torch.uint8, "index": torch.int64, "bad_samples": torch.int64}.get(
                k, torch.float32), k
            assert not torch.isnan(v.float()).any(), k


@pytest.mark.parametrize("workers", [0, 2])
def test_batches_hold_the_stacked_samples_in_storage_of_their_own(outs, workers):
    """Batches are the samples stacked (compared with numpy's own stack of the per-sample
    crops), and no two tensors share storage, whether the batch was made in a worker (shared
    memory blocks) or in-process: keeping one tensor keeps nothing else alive."""
    from hodata.output import Output
    from hodata.stream import _EvalSamples

    cfg = LoaderConfig(dirs=[outs / "s0-val"], batch_size=5, crop_size=48, object_points=20, num_workers=workers,
                       mode="eval")
    batch = next(iter(make_loader(cfg)))
    tensors = {k: v for k, v in batch.items() if torch.is_tensor(v)}
    ptrs = [v.untyped_storage().data_ptr() for v in tensors.values()]
    assert len(set(ptrs)) == len(ptrs)
    o = Output.open(outs / "s0-val")
    keys = o.index(["key"]).column("key").to_pylist()[:5]
    assert batch["key"] == keys
    one = _EvalSamples([o], cfg)
    items = [one[i] for i in range(5)]
    for k, v in tensors.items():
        if k in ("bad_samples",):
            continue
        np.testing.assert_array_equal(v.numpy(), np.stack([np.asarray(it[k]) for it in items]), err_msg=k)


@pytest.mark.parametrize("side, jitter", [("right", ()), ("left", ()), ("right", (0.4, 0.4, 0.4, 0.0)),
                                          ("right", (0.4, 0.4, 0.4, 0.1))])
def test_device_decoding_gives_the_cpu_paths_crop(side, jitter):
    """LoaderConfig(device_decode=True): the workers send the JPEG and the crop's affine, and
    to_device decodes and warps (here on the CPU: the fallback the GPU path shares its maths with).
    Targets are the CPU path's to the bit; pixels agree to a level or two (float bilinear against
    OpenCV's 1/32-pixel fixed point; float HSV against OpenCV's 8-bit HSV for the hue turn); a
    left hand is mirrored by the same affine."""
    from dataclasses import replace

    from hodata.stream import collate, to_device

    rng = np.random.default_rng(7)
    s = replace(_gradient_sample(rng, ".jpg", 0.5), side=side)
    for trial in range(4):
        # reduced_decode off: the device decodes at full size, so the CPU path must too to compare
        kw = dict(dirs=[], rotation=0.5, crop_size=64, color_jitter=jitter, flip_left=True, reduced_decode=False)
        cpu = process(s, None, LoaderConfig(**kw), np.random.default_rng(trial), np.random.default_rng(1))
        dev = process(s, None, LoaderConfig(**kw, device_decode=True), np.random.default_rng(trial),
                      np.random.default_rng(1))
        assert "image" not in dev and dev["jpeg"] == s.image
        for k in ("K", "joints2d", "joints3d", "crop_rotation", "flipped"):
            np.testing.assert_array_equal(dev[k], cpu[k])
        a = to_device(collate([cpu]), "cpu")["image"][0]
        b = to_device(collate([dev]), "cpu")
        assert not set(b) & {"jpeg", "crop_affine", "crop_jitter", "crop_size"}
        d = (b["image"][0] - a).abs() * 255
        if jitter and jitter[3]:
            assert d.mean() < 3 and (d > 12).float().mean() < 0.01, (d.mean(), d.max())
        else:
            assert d.mean() < 0.6 and d.max() <= 3.01, (d.mean(), d.max())


def test_device_decoding_through_the_loader(outs):
    """The same batches from the loader with and without device_decode (augmentation on, two
    workers), once to_device has made the images."""
    from hodata.stream import to_device

    base = dict(dirs=[outs / "s0-val"], batch_size=4, crop_size=64, object_points=20, num_workers=2,
                epoch_batches=2, shuffle_buffer=8, color_jitter=(0.3, 0.3, 0.3, 0.0), reduced_decode=False)
    for cpu, dev in zip(make_loader(LoaderConfig(**base)), make_loader(LoaderConfig(**base, device_decode=True))):
        assert cpu["key"] == dev["key"]
        dev = to_device(dev, "cpu")
        np.testing.assert_array_equal(dev["joints2d"].numpy(), cpu["joints2d"].numpy())
        d = (dev["image"] - to_device(cpu, "cpu")["image"]).abs() * 255
        assert d.mean() < 1.0, d.mean()


def test_batch_targets_equal_each_sample_alone(outs):
    """The training workers compute targets for a whole batch at once (crops.batch_targets). A
    batch mixing every case — left hands mirrored, 3D joints missing (2D joints moved by the
    crop's affine instead), nothing annotated, no object pose, an object absent from the table,
    another output's samples — equals each sample processed alone, row by row; and the rows
    without 3D joints hold the stored 2D joints mapped by A, computed here by hand."""
    from hodata.crops import batch_targets, crop_pixels
    from hodata.output import Output

    cfg = LoaderConfig(dirs=[], flip_left=True, rotation=0.7, object_points=50, crop_size=64)
    samples, tables = [], []
    for split in ("s0-val", "minus-val"):
        o = Output.open(outs / split)
        rows = o.index(["key", "side", "has_hand3d"]).to_pylist()
        for side in ("right", "left"):
            for r in [r for r in rows if r["side"] == side and r["has_hand3d"]][:3]:
                samples.append(o.sample(r["key"]))
                tables.append(o.objects())
    lefts = [s for s in samples if s.side == "left"]
    assert lefts and len(lefts) < len(samples)  # both sides in the batch
    for no3d in (samples[1], samples[4]):  # a right and a left (mirrored) hand
        no3d.arrays["joints3d"] = np.full((21, 3), np.nan, np.float32)
        no3d.arrays["hand_verts"] = np.full((778, 3), np.nan, np.float32)
    bare = samples[2]
    for name in ("joints3d", "joints2d", "hand_verts", "mano_pose", "mano_to_cam", "obj_pose"):
        bare.arrays[name] = np.full_like(bare.arrays[name], np.nan)
    samples[3].object_id = "not-in-the-table"
    for s in samples:
        s.__dict__.pop("_flags", None)  # the arrays were changed after decoding
    seeds = [(i, 7) for i in range(len(samples))]
    pixels = [crop_pixels(s, cfg, np.random.default_rng(sd)) for s, sd in zip(samples, seeds)]
    batch = batch_targets(samples, pixels, tables, cfg, [np.random.default_rng([*sd, 1]) for sd in seeds])
    has3d = batch["has_hand3d"].tolist()
    assert has3d == [float(s.flags["has_hand3d"]) for s in samples] and has3d[1] == has3d[2] == has3d[4] == 0
    assert batch["flipped"].tolist() == [float(s.side == "left") for s in samples]
    has_obj = batch["has_obj_points"].tolist()
    assert has_obj == [float(s.flags["has_obj_pose"] and i != 3) for i, s in enumerate(samples)] and any(has_obj)
    for i, (s, sd) in enumerate(zip(samples, seeds)):
        alone = process(s, tables[i], cfg, np.random.default_rng(sd), np.random.default_rng([*sd, 1]))
        np.testing.assert_array_equal(alone["image"], pixels[i]["image"])
        for k, v in batch.items():
            if isinstance(v, list):
                assert v[i] == alone[k], k
            else:
                np.testing.assert_array_equal(v[i], alone[k], err_msg=f"{k} of sample {i}")
    # Each row by hand: the stored values turned by R, then mirrored where flipped.
    from hodata.geometry import rigid, transform_points

    for i, s in enumerate(samples):
        R, m = pixels[i]["R"], np.array([-1.0 if s.side == "left" else 1.0, 1.0, 1.0])
        a = {k: v.astype(np.float64) for k, v in s.arrays.items()}
        j3 = a["joints3d"] @ R.T * m
        np.testing.assert_allclose(batch["joints3d"][i], np.nan_to_num(j3), atol=1e-6)
        root = j3[0] if np.isfinite(j3[0]).all() else np.zeros(3)
        np.testing.assert_allclose(batch["root3d"][i], root, atol=1e-6)
        np.testing.assert_allclose(batch["joints3d_rel"][i], j3 - root if np.isfinite(j3).all() else 0, atol=1e-6)
        if np.isfinite(a["mano_to_cam"]).all():
            np.testing.assert_allclose(batch["mano_to_cam"][i], np.diag([*m, 1.0]) @ rigid(R, [0, 0, 0])
                                       @ a["mano_to_cam"], atol=1e-6)
        if has_obj[i]:
            pts = tables[i].get(s.object_id)[2]
            pick = np.random.default_rng([*seeds[i], 1]).choice(len(pts), size=50, replace=len(pts) < 50)
            np.testing.assert_allclose(batch["obj_points"][i], transform_points(a["obj_pose"], pts[pick]) @ R.T * m,
                                       atol=1e-6)
        else:
            assert not batch["obj_points"][i].any()
    for i in (1, 4):
        A = pixels[i]["A"].astype(np.float64)
        j2 = samples[i].arrays["joints2d"].astype(np.float64) @ A[:, :2].T + A[:, 2]
        if samples[i].side == "left":
            j2[:, 0] = 63 - j2[:, 0]  # the mirror: u -> (S - 1) - u
        np.testing.assert_allclose(batch["joints2d"][i], j2, atol=1e-3)
    assert not batch["joints2d"][2].any() and batch["has_hand2d"][2] == 0


@pytest.mark.parametrize("workers", [0, 2])
def test_hostile_samples_are_skipped_not_batched(outs, tmp_path, workers):
    """Samples whose members parse but are not the schema's — an unhashable object id, a numeric
    side, joints of another shape, a JPEG that does not decode — are each rejected alone, as bad
    samples; the batches they
    would have joined are filled by others and the epoch goes on (the workers stack whole
    batches at once, so nothing hostile may reach that stage)."""
    from hodata import npio
    from hodata.tario import ShardTarWriter, iter_tar_samples

    hostile = tmp_path / "hostile"
    shutil.copytree(outs / "s0-val", hostile)
    changed = 0
    for shard in sorted(hostile.glob("*.tar")):
        samples = list(iter_tar_samples(shard))
        with open(shard, "wb") as f:
            w = ShardTarWriter(f, mtime=0)
            for i, (key, fields) in enumerate(samples):
                meta = json.loads(fields["meta.json"])
                if i % 4 == 0:
                    meta["object_id"] = ["not", "a", "string"]
                elif i % 4 == 1:
                    meta["side"] = 1
                elif i % 4 == 2:
                    fields["joints3d.npy"] = npio.npy_bytes(np.zeros((20, 3), np.float32))
                elif i % 8 == 7:  # fails only when its pixels are made, after the batch is planned
                    fields["rgb.jpg"] = b"\xff\xd8\xff" + bytes(100)
                if i % 8 != 3:
                    changed += 1
                w.write_sample(key, {**fields, "meta.json": json.dumps(meta).encode()})
            w.close()
    loader = make_loader(LoaderConfig(dirs=[hostile], batch_size=4, num_workers=workers, epoch_batches=6,
                                      shuffle_buffer=8, crop_size=32, object_points=10))
    batches = list(loader)
    assert len(batches) == 6 and all(len(b["key"]) == 4 for b in batches) and changed > 100
    assert int(batches[-1]["bad_samples"]) >= 21  # seven of every eight skipped, counted in the worker


class _Pinned(torch.Tensor):
    """A tensor that says it is pinned (what pin_memory=True hands the main process)."""

    def is_pinned(self, *args, **kwargs):
        return True


def test_own_storage_copies_shared_views_and_keeps_pinned_tensors():
    """The main process gives each small tensor of a batch storage of its own, except the image
    and tensors already pinned (pin_memory copied those into page-locked storage of their own;
    copying again would lose the pinning). Pinning needs an accelerator, so a pinned tensor is
    stood in for by one that reports itself pinned."""
    from hodata.stream import _own_storage

    block = torch.arange(10.0)
    small, image = block[:4], block[4:]
    pinned = torch.ones(3).as_subclass(_Pinned)
    out = _own_storage({"joints": small, "image": image, "K": pinned, "key": ["a"]})
    assert out["image"] is image and out["K"] is pinned and out["key"] == ["a"]
    assert out["joints"].untyped_storage().data_ptr() != block.untyped_storage().data_ptr()
    assert out["joints"].untyped_storage().nbytes() == 16 and out["joints"].tolist() == [0.0, 1.0, 2.0, 3.0]


@pytest.mark.parametrize("workers", [0, 2])
def test_batch_blocks_are_reused_only_after_the_image_is_let_go(outs, workers, monkeypatch):
    """The workers reuse a batch's block once the main process has let go of its image, and never
    before. Images kept as the tensor, as a slice of it, or as a numpy view of it (the tensor
    itself dropped) keep their pixels to the end of a long epoch (compared with copies taken on
    arrival), while the blocks of the images dropped at once are reused: in-process, a 60-batch
    epoch makes only a few."""
    from hodata.stream import blocks
    from hodata.stream import config as stream_config

    made = [0]
    fresh = blocks._batch_block

    def counted(nbytes):
        made[0] += 1
        return fresh(nbytes)

    monkeypatch.setattr(blocks, "_batch_block", counted)
    cfg = LoaderConfig(dirs=[outs / "s0-val"], batch_size=4, num_workers=workers, epoch_batches=60,
                       shuffle_buffer=16, crop_size=32, object_points=10)
    kept, copies = [], []
    loader = make_loader(cfg)
    for i, batch in enumerate(loader):
        assert "lease" not in batch
        image = batch["image"]
        if i % 15 == 3:
            kept.append(image)
        elif i % 15 == 7:
            kept.append(image[1:3])
        elif i % 15 == 11:
            kept.append(image.numpy()[2])
        else:
            continue
        copies.append((kept[-1].numpy() if torch.is_tensor(kept[-1]) else kept[-1]).copy())
    assert len(kept) == 12
    for k, c in zip(kept, copies):
        np.testing.assert_array_equal(k.numpy() if torch.is_tensor(k) else k, c)
    # the samples differ from batch to batch, so a reused block would have shown in the kept images
    assert len({c.tobytes() for c in copies}) == len(copies)
    if workers == 0:
        # the pool's slots, at most one more for each kept image (its slot goes to a fresh block
        # when every slot is lent), and one for the first batch (its small arrays' room is known
        # only after it)
        assert made[0] <= stream_config.BATCH_BLOCKS_PER_WORKER + 12 + 1, made[0]
    pool = loader.dataset.pool
    lent_before = int((pool.lent > pool.returned).sum())
    del kept, batch, image
    import gc

    gc.collect()
    assert int((pool.lent > pool.returned).sum()) < lent_before


def test_block_pool_leases_by_hand():
    """The pool's bookkeeping, step by step against hand-worked leases (worker, slot, number):
    a free slot's block is reused; with every slot lent, the lease lent longest ago loses its
    slot to a fresh block, and returning that old lease frees nothing; returns out of order keep
    the highest; a restarted worker's numbers go on from the tables."""
    from hodata.stream import BlockPool

    pool = BlockPool(0, 2)
    b1, l1 = pool.take(100, 0)
    b2, l2 = pool.take(100, 0)
    assert l1.tolist() == [0, 0, 1] and l2.tolist() == [0, 1, 2] and b1 is not b2
    b3, l3 = pool.take(100, 0)  # both lent: slot 0 (lease 1, the oldest) gets a fresh block
    assert l3.tolist() == [0, 0, 3] and b3 is not b1 and b3 is not b2
    pool.give_back(l1)  # the evicted lease: slot 0 is still lent (to lease 3)
    b4, l4 = pool.take(100, 0)
    assert l4.tolist() == [0, 1, 4] and b4 is not b2
    pool.give_back(l3)
    b5, l5 = pool.take(100, 0)  # slot 0 free: its block again
    assert l5.tolist() == [0, 0, 5] and b5 is b3
    b6, l6 = pool.take(200, 0)  # nothing free, and a larger block asked for
    assert l6.tolist() == [0, 1, 6] and b6.nbytes() >= 200
    pool.give_back(l6)
    pool.give_back(l4)  # late, out of order: the slot stays free
    b7, l7 = pool.take(150, 0)
    assert l7.tolist() == [0, 1, 7] and b7 is b6
    restarted = BlockPool(0, 2)
    restarted.lent, restarted.returned = pool.lent, pool.returned
    _, l8 = restarted.take(100, 0)
    assert l8[2] == 8


def test_worker_batches_sent_by_reference_equal_in_process_batches(outs, monkeypatch):
    """Training batches made in 2 workers equal the in-process batches tensor for tensor (the
    same places: epoch sampling does not depend on the worker count), although after a block's
    first batch the workers send its tensors as places in it (``BlockPool.by_reference``): the
    file descriptors handed over (counted in the workers) number the blocks made, not the
    batches."""
    import multiprocessing
    import multiprocessing.resource_sharer as resource_sharer

    from hodata.stream import config as stream_config

    sent = multiprocessing.Value("i", 0)
    dup = resource_sharer.DupFd.__init__

    def counted(self, fd):
        with sent.get_lock():
            sent.value += 1
        dup(self, fd)

    monkeypatch.setattr(resource_sharer.DupFd, "__init__", counted)

    def batches(workers):
        cfg = LoaderConfig(dirs=[outs / "s0-val"], batch_size=4, num_workers=workers, epoch_batches=24, seed=3,
                           crop_size=32, object_points=10)
        return [{k: (v.clone() if torch.is_tensor(v) else v) for k, v in b.items()} for b in make_loader(cfg)]

    here, there = batches(0), batches(2)
    assert len(here) == len(there) == 24
    for a, b in zip(here, there):
        assert a.keys() == b.keys()
        for k in a:
            if torch.is_tensor(a[k]):
                assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
                assert torch.equal(a[k], b[k]), k
            else:
                assert a[k] == b[k], k
    # each worker: at most its pool's blocks, plus one for its first batch (the room for the small
    # arrays is known only after it); sent whole, it would be one descriptor a batch
    assert 2 <= sent.value <= 2 * (stream_config.BATCH_BLOCKS_PER_WORKER + 1) < 24, sent.value


def test_block_pool_sends_a_held_block_by_reference(monkeypatch):
    """By hand, in one process playing both sides: a block goes whole until the main process has
    had it; after that its tensors go as places and come back equal, on the block itself; a
    reference to a block the main process does not hold is refused."""
    from hodata.stream import BlockPool, blocks

    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: object())  # "in a worker"
    pool = BlockPool(2, 2)
    block, lease = pool.take(256, 1)  # worker 1's slot 0
    image = blocks._place(block, 0, {"image": ((2, 3), np.uint8)})["image"]
    image.copy_(torch.arange(6, dtype=torch.uint8).reshape(2, 3))
    batch = blocks.batch_of({"K": np.full((2, 2), 7.0, np.float32), "lease": lease, "key": ["a", "b"]}, image)
    first = pool.by_reference(batch, lease)
    assert all(not isinstance(v, blocks.InBlock) for v in first.values())
    assert first["block"].tolist() == [1, 0, 1]
    got = pool.lend_image(first)
    assert pool.mapped.tolist() == [[0, 0], [1, 0]] and set(got) == {"image", "K", "key"}
    import gc

    gc.collect()
    assert pool.returned.tolist() == [[0, 0], [0, 0]]  # the image is still held: its slot stays lent
    del first, got
    gc.collect()  # the image let go: the lease comes back, the slot is free again
    assert pool.returned.tolist() == [[0, 0], [1, 0]]
    block2, lease2 = pool.take(256, 1)
    assert block2 is block and lease2.tolist() == [1, 0, 2]
    image.copy_(torch.arange(10, 16, dtype=torch.uint8).reshape(2, 3))
    again = blocks.batch_of({"K": np.full((2, 2), 9.0, np.float32), "lease": lease2, "key": ["c", "d"]}, image)
    second = pool.by_reference(again, lease2)
    assert {k for k, v in second.items() if isinstance(v, blocks.InBlock)} == {"image", "K", "lease"}
    assert second["key"] == ["c", "d"]
    stray = dict(second, block=np.array([1, 1, 5], np.int64))
    back = pool.lend_image(second)
    assert back["image"].tolist() == [[10, 11, 12], [13, 14, 15]] and back["K"].tolist() == [[9.0, 9.0], [9.0, 9.0]]
    assert back["image"].untyped_storage().data_ptr() == block.data_ptr()
    with pytest.raises(RuntimeError, match="does not hold"):
        pool.lend_image(stray)

    # a batch pinned on its way (pin_memory=True) is a copy: its lease comes back at once, and the
    # copy is not remembered as the block
    _, lease3 = pool.take(256, 1)
    assert lease3.tolist() == [1, 1, 3]
    pinned = {"image": torch.zeros(2, 3, dtype=torch.uint8).as_subclass(_Pinned), "lease": lease3,
              "block": np.array([1, 1, 3], np.int64)}
    out = pool.lend_image(pinned)
    assert set(out) == {"image"} and pool.returned[1, 1] == 3 and pool.mapped[1, 1] == 0


def test_batch_arrays_go_after_the_image_where_the_block_has_room():
    """``batch_of`` lays the batch's arrays after the image, each on a 64-byte line (offsets worked
    by hand: a 6-byte image, then a 16-byte float32 array at byte 64, then three int64 at byte
    128), in the image's block when it has room and in a block of their own when it has not."""
    from hodata.stream import blocks

    values = {"K": np.full((2, 2), 7.0, np.float32), "lease": np.array([1, 2, 3], np.int64), "key": ["a", "b"]}
    roomy = blocks._place(torch.UntypedStorage(152), 0, {"image": ((2, 3), np.uint8)})["image"]
    out = blocks.batch_of(values, roomy)
    assert out["image"] is roomy and out["key"] == ["a", "b"]
    for k, byte in (("K", 64), ("lease", 128)):
        assert out[k].untyped_storage().data_ptr() == roomy.untyped_storage().data_ptr(), k
        assert out[k].storage_offset() * out[k].element_size() == byte, k
        assert out[k].numpy().dtype == values[k].dtype, k
        np.testing.assert_array_equal(out[k].numpy(), values[k])
    tight = blocks._place(torch.UntypedStorage(151), 0, {"image": ((2, 3), np.uint8)})["image"]
    out = blocks.batch_of(values, tight)
    for k, byte in (("K", 0), ("lease", 64)):  # their own block: from its start
        assert out[k].untyped_storage().data_ptr() != tight.untyped_storage().data_ptr(), k
        assert out[k].storage_offset() * out[k].element_size() == byte, k
        assert out[k].numpy().dtype == values[k].dtype, k
        np.testing.assert_array_equal(out[k].numpy(), values[k])
