"""What a conversion is asked to do (``ConvertOptions``), its checks, and the fingerprint of
everything that shapes the output (a resumed run must have the same one)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hodata import __version__, objects as objects_mod, schema
from hodata.errors import UsageError
from hodata.sources.base import Preset, Source


@dataclass
class ConvertOptions:
    out: Path
    name: str
    shard_size: int = 1000
    workers: int = 1
    partition: tuple[int, int] = (0, 1)
    resume: bool = True
    strict: bool = False
    dry_run: bool = False
    extras: tuple[str, ...] = ()
    progress: bool = True
    surface_points: int = objects_mod.DEFAULT_SURFACE_POINTS
    image_format: str = "source"  # "source" passes the file's bytes through; "jpg"/"png" re-encode
    jpeg_quality: int = 95
    max_side: int | None = None  # downscale images whose longer side exceeds this (K follows)
    remote_out: str | None = None  # object storage URL: ``out`` is then the local staging folder
    allow_empty: bool = False  # a preset that selects nothing is an error unless this is set


def check(source: Source, opts: ConvertOptions) -> None:
    """UsageError (naming the flag) for options this source or any conversion cannot honour."""
    bad = set(opts.extras) - set(source.extras_supported)
    if bad:
        raise UsageError(f"--with {','.join(sorted(bad))}: not available for {source.name} "
                         f"(supported: {', '.join(source.extras_supported) or 'none'})")
    if opts.image_format not in ("source", "jpg", "png"):
        raise UsageError(f"--image-format {opts.image_format}: expected source, jpg or png")
    if not 1 <= opts.jpeg_quality <= 100:
        raise UsageError(f"--jpeg-quality {opts.jpeg_quality}: expected 1..100")
    if opts.max_side is not None and opts.max_side < 16:
        raise UsageError(f"--max-side {opts.max_side}: must be >= 16")
    if opts.max_side and opts.extras:
        raise UsageError(f"--max-side cannot be combined with --with {','.join(opts.extras)} (extras keep the "
                         "source resolution)")
    if opts.shard_size < 1:
        raise UsageError(f"--shard-size {opts.shard_size}: must be >= 1")
    k, n_parts = opts.partition
    if not (n_parts >= 1 and 0 <= k < n_parts):
        raise UsageError(f"--partition {k}/{n_parts}: expected K/N with 0 <= K < N")
    root = source.root.resolve()
    out_abs = Path(opts.out).resolve()
    if out_abs == root or root in out_abs.parents:
        raise UsageError(f"--out {opts.out}: inside the dataset root {source.root}; write the output elsewhere")


def image_options(opts: ConvertOptions) -> dict:
    """How the stored images relate to the source files (the JPEG quality only when re-encoding)."""
    reencoded = opts.image_format == "jpg" or bool(opts.max_side)
    return {"format": opts.image_format, "max_side": opts.max_side,
            "jpeg_quality": opts.jpeg_quality if reencoded else None}


def fingerprint(source: Source, preset: Preset, opts: ConvertOptions) -> dict:
    return {"tool_version": __version__, "schema_version": schema.SCHEMA_VERSION, "dataset": source.name,
            "preset": preset.name, "root": str(source.root.resolve()), "source": source.fingerprint(),
            "extras": sorted(opts.extras), "shard_size": opts.shard_size, "name": opts.name,
            "surface_points": opts.surface_points, "images": image_options(opts)}


def _flatten(d, prefix=""):
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def fingerprint_diff(old: dict, new: dict) -> list[str]:
    """'option: old -> new' for each setting that differs between two fingerprints."""
    a, b = _flatten(old), _flatten(new)
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
