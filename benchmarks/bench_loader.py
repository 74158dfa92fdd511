"""Training-loader throughput: per-file loading, a plain webdataset pipeline and hodata's
streaming loader, against the decode limit.

    python benchmarks/bench_loader.py [--frames 7] [--workers 2] [--crop 256] [--work DIR]

On one generated DexYCB tree (subject 01, 100 sequences x 8 cameras x F frames, 640x480 JPEGs;
F = 7 gives 5,600 frames) converted to shards (s0-train + s0-val), in one run:

(a) naive per-file map-style loader, as the dataset toolkits do it: per sample open the JPEG,
    the labels npz and the sequence's meta.yml and the camera's intrinsics yml, then the same
    crop (2.2 x the joint box) and resize to 256x256;
(b) hodata's streaming loader over the shards (train mode, augmentation off so the work per
    sample is the same crop + resize), with its region decoding of the JPEG and, as a second
    row, with whole-image decoding (region_decode=False), and as a third, with the replacement
    sampling that was the default before exact epochs (the "before" of the epoch plan), and as a
    fourth with every batch's block handed to the main process whole, as a file descriptor (the
    "before" of BlockPool.by_reference), as a fifth with the region decoded as BGR and warped on
    three channels (the "before" of crops.REGION_CHANNELS = 4, BGRX), and as a sixth with the
    training default's augmentation (crop jitter, scale, rotation, colour jitter: more work a
    sample than the peers do); each with the mean anonymous memory of its workers;
(c) the decode limit: decoding the same JPEG bytes in full in a tight loop, one process, with
    OpenCV (the decoder of the webdataset peer) and with simplejpeg (hodata's full-size
    decoder: the same pixels, faster);
(d) a plain webdataset pipeline over the same shards doing the same work: cv2 decode of the
    full JPEG, the 2.2 x joint-box crop to the crop size, the arrays as numpy;
(e) litdata (when importable) streaming the same members, written once into its own chunks by
    its optimize(), with the same per-sample work as (d). mosaicml-streaming is not a peer here:
    0.13 pins numpy < 2.2 and needs transformers < 5, which cannot sit beside this project's
    numpy 2 and huggingface-hub 2 (datasets).

(a), (b), (d) and (e) use the same worker count and batch size, timed warm (files in the page cache;
--repeats runs of each, interleaved with (c), medians) and cold (evicted with
posix_fadvise(DONTNEED) first; one run), once with --workers and once with one worker (the
per-worker figure without contention for the 2 cores). Rates are samples/s after the first
batch — the steady rate of persistent workers — with the rate from the start (worker start-up
included) in brackets. Prints the ratios b/a, b/d and per-worker b/c; the last line is one JSON
object with every figure.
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
    ap.add_argument("--repeats", type=int, default=3, help="warm runs of each pipeline, interleaved; medians")
    a = ap.parse_args()
    from hodata.sources.dexycb import DexYCB
    from hodata import crops
    from hodata.stream import BlockPool, LoaderConfig, make_loader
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

    def timed(batches, B):
        """(samples/s from the start, samples/s after the first batch): the second is the
        steady rate of persistent workers, without their start-up."""
        t0 = time.perf_counter()
        it = iter(batches)
        next(it)
        t1 = time.perf_counter()
        k = 1 + sum(1 for _ in it)
        t2 = time.perf_counter()
        return k * B / (t2 - t0), (k - 1) * B / (t2 - t1)

    def run_a(cold, W):
        if cold:
            evict(tree_files)
        return timed(torch.utils.data.DataLoader(PerFileDataset(tree, rows, crop_size=a.crop), batch_size=B,
                                                 shuffle=True, num_workers=W, drop_last=True,
                                                 generator=torch.Generator().manual_seed(0)), B)

    def run_b(cold, W, region=True, sampling="epoch", whole_blocks=False, augment=False, channels=None):
        if cold:
            evict(shard_files)
        cfg = LoaderConfig(dirs=outs, batch_size=B, num_workers=W, augment=augment, epoch_batches=n_batches,
                           shuffle_buffer=500, crop_size=a.crop, region_decode=region, sampling=sampling)
        loader = make_loader(cfg)
        by_reference, region_channels = BlockPool.by_reference, crops.REGION_CHANNELS
        if whole_blocks:  # the transport before by_reference: every batch's block handed over whole
            BlockPool.by_reference = lambda self, batch, lease: batch
        if channels:  # 3: the region decoded as BGR and warped on three channels, as before BGRX
            crops.REGION_CHANNELS = channels
        try:
            rates = timed(loader, B)  # the workers start (fork) here, with the transport as set
        finally:
            BlockPool.by_reference, crops.REGION_CHANNELS = by_reference, region_channels
        return (*rates, _worker_memory_mb(loader))

    def run_d(cold, W):
        import webdataset as wds

        if cold:
            evict(shard_files)
        ds = (wds.WebDataset([str(p) for p in shard_files], shardshuffle=False, empty_check=False)
              .map(lambda s: plain_crop(s, a.crop)).batched(B, partial=False))
        return timed(torch.utils.data.DataLoader(ds, batch_size=None, num_workers=W), B)

    litdata_dir = work / "litdata"
    litdata = _litdata()
    if litdata is not None and not (litdata_dir / "index.json").exists():
        # The same members (JPEG bytes, every .npy) in litdata's chunks, written once.
        litdata.optimize(fn=_shard_members, inputs=[str(p) for p in shard_files], output_dir=str(litdata_dir),
                         chunk_bytes="64MB", num_workers=1)
    if litdata is not None and platform.system() == "Linux":
        import multiprocessing

        # litdata switches the process-wide start method to spawn; every loader here uses Linux's fork
        multiprocessing.set_start_method("fork", force=True)

    def run_e(cold, W):
        if cold:
            evict([p for p in litdata_dir.iterdir() if p.is_file()])
        ds = _litdata_crops(str(litdata_dir), a.crop)
        return timed(torch.utils.data.DataLoader(ds, batch_size=B, num_workers=W, drop_last=True,
                                                 collate_fn=_stack), B)

    jpegs = [p.read_bytes() for p in sorted(tree.glob("*/*/*/color_*.jpg"))][:2000]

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

    # The crop rectangles of the same frames, for the region decoder's own rate (decode only).
    from hodata import schema
    from hodata.tario import iter_tar_samples

    region_jobs = []
    for shard in shard_files:
        for _, fields in iter_tar_samples(shard):
            s = schema.decode(fields)
            A, _, _ = crops.crop_transform(s, LoaderConfig(dirs=[], crop_size=a.crop), None)
            box = crops._source_box(A, a.crop, s.width, s.height)
            if box is not None:
                region_jobs.append((s.image, box, (s.width, s.height)))
            if len(region_jobs) >= len(jpegs):
                break
        if len(region_jobs) >= len(jpegs):
            break

    def run_c_region():
        t = time.perf_counter()
        for data, box, size in region_jobs:
            images.decode_region(data, box, size)
        return len(region_jobs) / (time.perf_counter() - t)

    from statistics import median

    from hodata import images

    cv2.setNumThreads(1)
    print(f"{n} samples, batch {B}, workers {W}, crop {a.crop}, cores {os.cpu_count()}, "
          f"{platform.processor() or platform.machine()}, region decoder "
          f"{'built' if images.REGION_DECODE else 'NOT built (whole images decoded)'}, median of {a.repeats} "
          "interleaved warm runs")
    res = {"benchmark": "loader", "samples": n, "batch": B, "crop": a.crop, "cores": os.cpu_count(),
           "region_decoder": images.REGION_DECODE, "repeats": a.repeats, "runs": []}
    for workers in sorted({W, 1}, reverse=True):
        for cold in (False, True):
            label = f"{'cold' if cold else 'warm'}, {workers} worker{'s' if workers > 1 else ''}"
            reps = 1 if cold else a.repeats
            m: dict[str, list] = {k: [] for k in ("c", "cs", "cr", "a", "b", "b_whole", "b_repl", "b_sent", "b_bgr",
                                               "b_aug", "d", "e")}
            for r in range(reps):  # interleaved, so the machine's drift hits every pipeline alike
                m["c"].append(run_c())
                m["cs"].append(run_c_simplejpeg())
                if images.REGION_DECODE:
                    m["cr"].append(run_c_region())
                if r == 0:
                    m["a"].append(run_a(cold, workers))
                m["b"].append(run_b(cold, workers))
                m["b_whole"].append(run_b(cold, workers, region=False))
                m["b_repl"].append(run_b(cold, workers, sampling="replacement"))
                m["b_sent"].append(run_b(cold, workers, whole_blocks=True))
                m["b_bgr"].append(run_b(cold, workers, channels=3))
                m["b_aug"].append(run_b(cold, workers, augment=True))
                m["d"].append(run_d(cold, workers))
                if litdata is not None:
                    m["e"].append(run_e(cold, workers))
            c, cs = median(m["c"]), median(m["cs"])
            cr = median(m["cr"]) if m["cr"] else None
            run = {"workers": workers, "cold": cold, "decode_limit": c, "decode_limit_simplejpeg": cs,
                   "region_decode_rate": cr}
            for k in ("a", "b", "b_whole", "b_repl", "b_sent", "b_bgr", "b_aug", "d", "e"):
                if m[k]:
                    run[k + "_total"] = median(x[0] for x in m[k])
                    run[k + "_steady"] = median(x[1] for x in m[k])
                    if len(m[k][0]) > 2:
                        run[k + "_worker_mb"] = median(x[2] for x in m[k])
            fa, fb, fbw, fd = (run[k + "_steady"] for k in ("a", "b", "b_whole", "d"))
            run.update(b_over_a=fb / fa, b_over_d=fb / fd, per_worker_b_over_c=fb / workers / c,
                       per_worker_b_over_c_simplejpeg=fb / workers / cs, region_gain=fb / fbw,
                       b_over_d_total=run["b_total"] / run["d_total"])
            res["runs"].append(run)
            print(f"[{label}] (c) decode limit, 1 process: {c:6.0f}/s OpenCV, {cs:.0f}/s simplejpeg"
                  + (f"; the crop rectangles alone (hodata's region decoder): {cr:.0f}/s" if cr else ""))
            print(f"[{label}] samples/s after the first batch (from the start):")
            print(f"[{label}]   (a) per-file loader          {fa:6.0f} ({run['a_total']:.0f})")
            print(f"[{label}]   (d) plain webdataset         {fd:6.0f} ({run['d_total']:.0f})")
            if m["e"]:
                fe = run["e_steady"]
                run["b_over_e"] = fb / fe
                print(f"[{label}]   (e) litdata                  {fe:6.0f} ({run['e_total']:.0f})   b/e {fb / fe:.2f}")
            print(f"[{label}]   (b) hodata, whole-image decode {fbw:4.0f} ({run['b_whole_total']:.0f})")
            fr = run["b_repl_steady"]
            run["epoch_over_replacement"] = fb / fr
            print(f"[{label}]   (b) hodata, replacement sampling (before) {fr:4.0f} ({run['b_repl_total']:.0f}), "
                  f"worker memory {run['b_repl_worker_mb']:.0f} MB anonymous")
            fs = run["b_sent_steady"]
            run["by_reference_gain"] = fb / fs
            print(f"[{label}]   (b) hodata, every batch's block sent whole (before) {fs:4.0f} ({run['b_sent_total']:.0f})"
                  f"   by reference / whole {fb / fs:.2f}")
            f3 = run["b_bgr_steady"]
            run["bgrx_gain"] = fb / f3
            print(f"[{label}]   (b) hodata, the region as BGR, a 3-channel warp (before) {f3:4.0f} "
                  f"({run['b_bgr_total']:.0f})   BGRX / BGR {fb / f3:.2f}")
            f_aug = run["b_aug_steady"]
            print(f"[{label}]   (b) hodata, the training default (augmentation on) {f_aug:4.0f} ({run['b_aug_total']:.0f})"
                  f"   {f_aug / fb:.2f}x augmentation off")
            print(f"[{label}]   (b) hodata, epoch sampling: worker memory {run['b_worker_mb']:.0f} MB anonymous; "
                  f"epoch / replacement {fb / fr:.2f}")
            print(f"[{label}]   (b) hodata stream loader     {fb:6.0f} ({run['b_total']:.0f})   b/a {fb / fa:.2f}   "
                  f"b/d {fb / fd:.2f} ({run['b_over_d_total']:.2f})   per-worker b/c {fb / workers / c:.2f} "
                  f"(simplejpeg limit {fb / workers / cs:.2f})   region decoding {fb / fbw:.2f}x")
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res))
    return 0


def _worker_memory_mb(loader) -> float:
    """Mean anonymous resident memory (MB) of the loader's worker processes (RssAnon: what a
    worker holds of its own; torch's libraries are shared with the parent), 0 in-process."""
    procs = getattr(getattr(loader, "_it", None), "_workers", None) or []
    sizes = []
    for p in procs:
        try:
            for line in Path(f"/proc/{p.pid}/status").read_text().splitlines():
                if line.startswith("RssAnon:"):
                    sizes.append(int(line.split()[1]) / 1024)
        except OSError:
            pass
    return float(np.mean(sizes)) if sizes else 0.0


def _litdata():
    """litdata when importable (a peer: not a hodata dependency). It needs torchvision, which does
    not import beside every torch build; ``pip install --no-deps litdata lightning-utilities
    tifffile obstore`` is enough for what this benchmark uses."""
    try:
        import litdata
    except Exception:  # noqa: BLE001 - missing, or broken by its own dependencies
        print("(e) litdata: not importable, skipped")
        return None
    return litdata


def _shard_members(shard: str):
    """litdata's optimize() function: one shard's samples as dicts of their raw members."""
    from hodata.tario import iter_tar_samples

    for _, fields in iter_tar_samples(shard):
        yield {k: v for k, v in fields.items() if k == "rgb.jpg" or k.endswith(".npy")}


def _litdata_crops(input_dir: str, crop_size: int):
    """litdata's StreamingDataset with the plain pipeline's per-sample work (plain_crop)."""
    from litdata import StreamingDataset

    class Crops(StreamingDataset):
        def __getitem__(self, index):
            return plain_crop(super().__getitem__(index), crop_size)

    return Crops(input_dir, shuffle=True, seed=0)


def _stack(items: list[dict]) -> dict:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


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
