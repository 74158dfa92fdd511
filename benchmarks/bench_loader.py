"""Training-loader throughput: per-file loading, a plain webdataset pipeline and hodata's
streaming loader, against the decode limit.

    python benchmarks/bench_loader.py [--frames 7] [--workers 2] [--crop 256] [--work DIR]

On one generated DexYCB tree (subject 01, 100 sequences x 8 cameras x F frames, 640x480 JPEGs;
F = 7 gives 5,600 frames) converted to shards (s0-train + s0-val), in one run:

(a) naive per-file map-style loader, as the dataset toolkits do it: per sample open the JPEG,
    the labels npz and the sequence's meta.yml and the camera's intrinsics yml, then the same
    crop (2.2 x the joint box) and resize to 256x256;
(b) hodata's streaming loader over the shards (train mode, augmentation off so the work per
    sample is the same crop + resize);
(c) the decode limit: decoding the same JPEG bytes in full in a tight loop, one process, with
    OpenCV (the decoder of the webdataset peer) and with simplejpeg (hodata's full-size
    decoder: the same pixels, faster);
(d) a plain webdataset pipeline over the same shards doing the same work: cv2 decode of the
    full JPEG, the 2.2 x joint-box crop to the crop size, the arrays as numpy.

(a), (b) and (d) use the same worker count and batch size, timed warm (files in the page cache)
and cold (evicted with posix_fadvise(DONTNEED) first), once with --workers and once with one
worker (the per-worker figure without contention for the 2 cores). Prints samples/s and the
ratios b/a, b/d and per-worker b/c; the last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from common import evict

import cv2
import numpy as np
import torch
import yaml


class PerFileDataset(torch.utils.data.Dataset):
    """What a toolkit-style loader does for every sample."""

    def __init__(self, tree: Path, rows: list[dict], crop_size=256, crop_scale=2.2):
        self.tree, self.rows, self.S, self.scale = tree, rows, crop_size, crop_scale

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        from hodata import geometry

        r = self.rows[i]
        cam = self.tree / r["subject"] / r["sequence"] / r["serial"]
        img = cv2.imread(str(cam / f"color_{r['frame']:06d}.jpg"), cv2.IMREAD_COLOR)
        lab = np.load(cam / f"labels_{r['frame']:06d}.npz")
        j2 = lab["joint_2d"][0].astype(np.float64)
        j3 = lab["joint_3d"][0].astype(np.float64)
        _ = lab["pose_m"], lab["pose_y"]
        with open(self.tree / r["subject"] / r["sequence"] / "meta.yml") as f:
            yaml.safe_load(f)
        with open(self.tree / "calibration" / "intrinsics" / f"{r['serial']}_640x480.yml") as f:
            yaml.safe_load(f)
        if (j2 == -1).all():
            box = np.array([80.0, 0, 560, 480]) / self.scale
            box = np.array([320 - 240 / self.scale, 240 - 240 / self.scale, 320 + 240 / self.scale, 240 + 240 / self.scale])
        else:
            box = geometry.box_from_points(j2)
        x0, y0, x1, y1 = geometry.crop_box(box, self.scale)
        s = self.S / max(x1 - x0, 1.0)
        A = np.array([[s, 0, -s * x0], [0, s, -s * y0]])
        crop = cv2.warpAffine(img, A, (self.S, self.S), flags=cv2.INTER_LINEAR)
        crop = cv2.cvtColor(crop, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0 - 0.5
        return {"image": torch.from_numpy(crop.transpose(2, 0, 1).copy()), "joints3d": torch.from_numpy(j3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=7)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--crop", type=int, default=256, help="crop side (256 as the model; smaller crops let the "
                                                           "JPEG be decoded at reduced scale)")
    ap.add_argument("--work", type=Path, default=None)
    a = ap.parse_args()
    from hodata.sources.dexycb import DexYCB
    from hodata.stream import LoaderConfig, make_loader
    from hodata.output import MANIFEST, Output
    from hodata.conversion import ConvertOptions, convert

    work = a.work or Path(tempfile.mkdtemp(prefix="hodata-bench-loader-"))
    tree = work / f"DexYCB-f{a.frames}"
    if not (tree / "calibration").exists():
        from hodata.synthetic import dexycb

        dexycb.generate(tree, subjects=(0,), frames_per_sequence=a.frames, with_depth=False, seed=0)
    outs, rows = [], []
    for split in ("s0-train", "s0-val"):
        out = work / f"shards-{split}"
        if not (out / MANIFEST).exists():
            convert(DexYCB(tree), split, ConvertOptions(out=out, name=f"dexycb-{split}", workers=a.workers,
                                                        shard_size=200, progress=False))
        outs.append(out)
        rows += Output.open(out).index(["subject", "sequence", "serial", "frame"]).to_pylist()
    n = len(rows)
    B, W = a.batch_size, a.workers
    n_batches = n // B
    tree_files = [p for p in tree.glob("*/*/*/*") if p.is_file()] + list(tree.glob("*/*/meta.yml"))
    shard_files = [p for o in outs for p, _ in Output.open(o).shards]

    def run_a(cold, W):
        if cold:
            evict(tree_files)
        dl = torch.utils.data.DataLoader(PerFileDataset(tree, rows, crop_size=a.crop), batch_size=B, shuffle=True,
                                         num_workers=W, drop_last=True, generator=torch.Generator().manual_seed(0))
        t = time.perf_counter()
        k = sum(1 for _ in dl)
        return k * B / (time.perf_counter() - t)

    def run_b(cold, W):
        if cold:
            evict(shard_files)
        cfg = LoaderConfig(dirs=outs, batch_size=B, num_workers=W, augment=False, epoch_batches=n_batches,
                           shuffle_buffer=500, crop_size=a.crop)
        t = time.perf_counter()
        loader = make_loader(cfg)
        k = sum(1 for _ in loader)
        return k * B / (time.perf_counter() - t)

    def run_d(cold, W):
        import webdataset as wds

        if cold:
            evict(shard_files)
        ds = (wds.WebDataset([str(p) for p in shard_files], shardshuffle=False, empty_check=False)
              .map(lambda s: plain_crop(s, a.crop)).batched(B, partial=False))
        dl = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=W)
        t = time.perf_counter()
        k = sum(1 for _ in dl)
        return k * B / (time.perf_counter() - t)

    jpegs = [p.read_bytes() for p in sorted(tree.glob("*/*/*/color_*.jpg"))]

    def run_c():
        t = time.perf_counter()
        for data in jpegs:
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return len(jpegs) / (time.perf_counter() - t)

    def run_c_simplejpeg():
        import simplejpeg

        t = time.perf_counter()
        for data in jpegs:
            simplejpeg.decode_jpeg(data, colorspace="BGR")
        return len(jpegs) / (time.perf_counter() - t)

    cv2.setNumThreads(1)
    print(f"{n} samples, batch {B}, workers {W}, crop {a.crop}, cores {os.cpu_count()}, "
          f"{platform.processor() or platform.machine()}")
    c = run_c()
    cs = run_c_simplejpeg()
    res = {"benchmark": "loader", "samples": n, "batch": B, "crop": a.crop, "cores": os.cpu_count(),
           "decode_limit": c, "decode_limit_simplejpeg": cs, "runs": []}
    print(f"(c) decode limit, 1 process      : {c:8.0f} samples/s (OpenCV), {cs:.0f} samples/s (simplejpeg)")
    for workers in sorted({W, 1}, reverse=True):
        for cold in (False, True):
            label = f"{'cold' if cold else 'warm'}, {workers} worker{'s' if workers > 1 else ''}"
            fa, fb, fd = run_a(cold, workers), run_b(cold, workers), run_d(cold, workers)
            res["runs"].append({"workers": workers, "cold": cold, "per_file": fa, "hodata": fb, "webdataset": fd,
                                "b_over_a": fb / fa, "b_over_d": fb / fd, "per_worker_b_over_c": fb / workers / c,
                                "per_worker_b_over_c_simplejpeg": fb / workers / cs})
            print(f"[{label}] (a) per-file loader       : {fa:8.0f} samples/s")
            print(f"[{label}] (d) plain webdataset      : {fd:8.0f} samples/s")
            print(f"[{label}] (b) hodata stream loader  : {fb:8.0f} samples/s   b/a {fb / fa:.2f}   b/d {fb / fd:.2f}   "
                  f"per-worker b/c {fb / workers / c:.2f} (simplejpeg limit {fb / workers / cs:.2f})")
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res))
    return 0


def plain_crop(sample: dict, crop_size: int, crop_scale: float = 2.2) -> dict:
    """The plain pipeline's per-sample work: decode the JPEG, read the arrays, crop around the
    2D joints (the same box rule as the model's crop), resize."""
    import io

    from hodata import geometry

    img = cv2.imdecode(np.frombuffer(sample["rgb.jpg"], np.uint8), cv2.IMREAD_COLOR)
    arrays = {k: np.load(io.BytesIO(v)) for k, v in sample.items() if k.endswith(".npy")}
    j2 = arrays["joints2d.npy"].astype(np.float64)
    if np.isfinite(j2).all():
        x0, y0, x1, _ = geometry.crop_box(geometry.box_from_points(j2), crop_scale)
    else:
        x0, y0, x1 = 80.0, 0.0, 560.0
    s = crop_size / max(x1 - x0, 1.0)
    A = np.array([[s, 0, -s * x0], [0, s, -s * y0]])
    crop = cv2.warpAffine(img, A, (crop_size, crop_size), flags=cv2.INTER_LINEAR)
    return {"image": torch.from_numpy(np.ascontiguousarray(crop[..., ::-1].transpose(2, 0, 1))),
            "joints3d": torch.from_numpy(arrays["joints3d.npy"])}


if __name__ == "__main__":
    raise SystemExit(main())
