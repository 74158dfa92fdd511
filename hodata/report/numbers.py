"""The numbers of ``hodata stats``, from outputs' ``index.parquet`` and ``manifest.json`` (quick on
the full datasets), plus what only the samples hold (joint positions beyond the wrist, the drawn
sample grid) from at most ``samples`` samples of at most ``SAMPLE_SHARDS`` shards.

Every number the report shows is in the dict ``output_stats`` returns (``stats.json``).
Dataset-agnostic: the categorical columns are the output's identifier columns plus side and
object; the histograms are of the index's summary columns.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from hodata import conventions, schema
from hodata.visualize import evenly_spaced, output_label

# Categorical columns with at most this many values get a bar plot (all go into stats.json).
MAX_BAR_CATEGORIES = 60
FIT = "fit"  # bin edges fitted to the data of all outputs shown together (see fitted_edges)
HISTOGRAMS = {  # name: (caption, unit, bin edges or FIT); values outside the edges are counted, not clipped
    "hand_obj_dist_mm": ("Hand–object minimum distance (21 joints to the posed object vertices)", "mm", FIT),
    "wrist_z": ("Hand depth (z of the wrist in the camera frame)", "m", FIT),
    "hand_box_px": ("2D hand box size (longer side)", "px", FIT),
    "joints_in_image": ("Joints inside the image", "joints", np.arange(-0.5, 22, 1.0)),
    "image_kb": ("Image bytes per sample", "kB", FIT),
}
# Viewpoint and articulation: shown for right and left hands apart (a mirrored hand shows here).
POSE_HISTOGRAMS = {
    "hand_azimuth_deg": ("Viewpoint: hand direction azimuth (wrist → middle MCP; 0 = away from the camera)", "°",
                         np.linspace(-180, 180, 37)),
    "hand_elevation_deg": ("Viewpoint: hand direction elevation (+90 = up in the image)", "°",
                           np.linspace(-90, 90, 37)),
    "palm_view_deg": ("Viewpoint: palm normal to camera angle (0 = palm faces the camera)", "°",
                      np.linspace(0, 180, 37)),
    "finger_flexion_deg": ("Articulation: finger flexion (MCP + PIP + DIP bend, mean over fingers)", "°", FIT),
}
# Plotted only for outputs whose index has them (ObMan's GraspIt metrics).
OPTIONAL_HISTOGRAMS = {
    "grasp_quality": ("Grasp quality (GraspIt)", "", FIT),
    "grasp_epsilon": ("Grasp epsilon quality (GraspIt)", "", FIT),
    "grasp_volume": ("Grasp volume quality (GraspIt)", "", FIT),
}
ALL_HISTOGRAMS = {**HISTOGRAMS, **POSE_HISTOGRAMS, **OPTIONAL_HISTOGRAMS}
SIDES = ("right", "left")
WRIST_GRID = 20  # cells per side of the wrist- and joint-position heatmaps
FIT_BINS = 40
FIT_QUANTILES = (0.005, 0.995)  # the fitted range leaves the extreme 0.5 % each side out (counted as below / above)
DEFAULT_SAMPLES = 300  # samples read from the shards for the joint distributions and the grid
SAMPLE_SHARDS = 4  # ... from at most this many shards, spread over the output (a remote one downloads them)


# --- reading ------------------------------------------------------------------------------
def _load(out) -> tuple[dict, pa.Table, object]:
    """The manifest, the index as an Arrow table and the opened output. Columns stay columnar
    (numbers as numpy arrays below), so a 500,000-sample output needs tens of MB, not a Python
    object per value."""
    from hodata.output import Output

    o = Output.open(out, require_shards=False)
    return o.manifest, o.index(), o


def _numbers(table, name: str) -> np.ndarray:
    """A column as float64, NaN where null (empty when the index lacks the column)."""
    if name not in table.column_names:
        return np.zeros(0)
    return np.asarray(table.column(name).cast(pa.float64()).to_numpy(), dtype=np.float64)


def label(manifest: dict, out) -> str:
    """How the report names an output: dataset, release and preset."""
    version = f" {manifest['dataset_version']}" if manifest.get("dataset_version") else ""
    return f"{manifest.get('dataset')}{version} {manifest.get('preset')}" if manifest.get("preset") else str(out)


def _counts(column) -> dict[str, int]:
    """Occurrences of each value of an Arrow column, by text (null as "")."""
    if pa.types.is_string(column.type) or pa.types.is_large_string(column.type):
        vc = pc.value_counts(column)
        found = {("" if v is None else v): int(c) for v, c in zip(vc.field("values").to_pylist(),
                                                                  vc.field("counts").to_pylist())}
        return dict(sorted(found.items()))
    return dict(sorted(Counter("" if v is None else str(v) for v in column.to_pylist()).items()))


# --- histograms -----------------------------------------------------------------------------
def _nice_step(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 × 10^k that is ≥ x (x > 0): bin widths people read."""
    k = math.floor(math.log10(x))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * 10.0 ** k >= x * (1 - 1e-12):
            return m * 10.0 ** k
    return 10.0 ** (k + 1)


def fitted_edges(values, bins: int = FIT_BINS) -> np.ndarray:
    """Bin edges that fit the data: about ``bins`` bins of a round width over the central 99 %
    of the finite values (the rest is counted below / above the range, never folded in), so
    data at 35–38 kB get a 35–38 axis, not 0–40."""
    a = np.asarray(values, np.float64)
    a = a[np.isfinite(a)]
    if not len(a):
        return np.linspace(0.0, 1.0, bins + 1)
    lo, hi = (float(q) for q in np.quantile(a, FIT_QUANTILES))
    if hi - lo <= 1e-12 * max(1.0, abs(hi)):  # (nearly) one value: a small range around it
        pad = max(abs(lo) * 0.05, 1e-3)
        lo, hi = lo - pad, hi + pad
    step = _nice_step((hi - lo) / bins)
    first, last = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
    last = max(last, first + 1)
    return np.round(np.arange(first, last + 1) * step, 12)


def histogram(values, edges) -> dict:
    """Counts in the bins; values outside the edges are counted as ``below`` / ``above`` (never
    folded into the end bins) and missing values (null, NaN) as ``missing``."""
    values = np.asarray(values, dtype=np.float64)  # None -> NaN
    a = values[np.isfinite(values)]
    edges = np.asarray(edges, np.float64)
    inside = a[(a >= edges[0]) & (a <= edges[-1])]
    counts, _ = np.histogram(inside, bins=edges)
    return {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts], "n": int(len(a)),
            "missing": len(values) - int(len(a)), "below": int((a < edges[0]).sum()),
            "above": int((a > edges[-1]).sum()),
            "mean": float(a.mean()) if len(a) else None, "median": float(np.median(a)) if len(a) else None,
            "min": float(a.min()) if len(a) else None, "max": float(a.max()) if len(a) else None}


def _derived(table) -> dict[str, np.ndarray]:
    """The histogrammed quantities of one index, by name (empty arrays for absent columns)."""
    cols = set(table.column_names)
    d = {
        "hand_obj_dist_mm": _numbers(table, "hand_obj_dist_mm"),
        "wrist_z": _numbers(table, "wrist_z"),
        "hand_box_px": np.maximum(_numbers(table, "hand_bbox_w"), _numbers(table, "hand_bbox_h")),  # NaN if either is
        "joints_in_image": np.where(_numbers(table, "has_hand2d") == 1, _numbers(table, "joints_in_image"), np.nan)
        if "joints_in_image" in cols and "has_hand2d" in cols else np.zeros(0),
        "image_kb": _numbers(table, "image_bytes") / 1000.0,
    }
    d.update({k: _numbers(table, k) for k in POSE_HISTOGRAMS})
    d.update({k: _numbers(table, k) for k in OPTIONAL_HISTOGRAMS if k in cols})
    return d


def shared_edges(deriveds: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One set of bin edges per quantity for all outputs shown together (so their curves
    compare bin for bin): the fixed ranges of bounded quantities, else fitted to their union."""
    edges = {}
    for name, (_, _, fixed) in ALL_HISTOGRAMS.items():
        parts = [d[name] for d in deriveds if name in d]
        if not parts:
            continue
        edges[name] = fitted_edges(np.concatenate(parts)) if isinstance(fixed, str) else np.asarray(fixed)
    return edges


# --- what only the samples hold -------------------------------------------------------------------
def sampled_keys(table, k: int, shards: int = SAMPLE_SHARDS) -> list[str]:
    """``k`` keys spread evenly over the rows of at most ``shards`` shards, themselves spread
    evenly over the output (first and last included): a full dataset's report reads a few
    shards, not one per sample."""
    if "key" not in table.column_names or k <= 0:
        return []
    keys = table.column("key").to_pylist()
    if "shard" in table.column_names:
        of = table.column("shard").to_pylist()
        names = list(dict.fromkeys(of))  # in the index's order
        chosen = {names[i] for i in evenly_spaced(len(names), shards)}
        rows = [i for i, s in enumerate(of) if s in chosen]
    else:
        rows = list(range(len(keys)))
    return [keys[rows[i]] for i in evenly_spaced(len(rows), k)]


def joint_stats(output, keys: list[str]) -> dict:
    """Per-joint distributions of the given samples: the distance of each joint from the wrist
    (mm; quantiles 5/25/50/75/95 %, by side) and where all 21 joints fall in the image (a
    heatmap of u/width, v/height). Samples without 3D (2D) joints are left out of those parts."""
    dists = {s: [] for s in SIDES}
    uv = []
    unreadable = 0
    for key in keys:
        try:
            s = output.sample(key)
        except Exception:  # noqa: BLE001 - a damaged sample: counted; hodata verify says which
            unreadable += 1
            continue
        a = s.arrays
        if s.flags["has_hand3d"]:
            j = np.asarray(a["joints3d"], np.float64)
            d = 1000.0 * np.linalg.norm(j - j[conventions.ROOT_JOINT], axis=1)
            dists.setdefault(s.side, []).append(d)
        if s.flags["has_hand2d"] and s.width and s.height:
            j2 = np.asarray(a["joints2d"], np.float64)
            uv.append(j2 / np.array([s.width, s.height], np.float64))
    quantiles = (5, 25, 50, 75, 95)
    by_side = {}
    for side, rows in dists.items():
        if rows:
            q = np.percentile(np.asarray(rows), quantiles, axis=0)  # (5, 21)
            by_side[side] = {"n": len(rows), **{f"p{p}": [round(float(x), 3) for x in q[i]]
                                                for i, p in enumerate(quantiles)}}
    pts = np.concatenate(uv) if uv else np.zeros((0, 2))
    pts = pts[np.isfinite(pts).all(1)]
    grid = np.histogram2d(pts[:, 1], pts[:, 0], bins=WRIST_GRID, range=[[0, 1], [0, 1]])[0] if len(pts) \
        else np.zeros((WRIST_GRID, WRIST_GRID))
    return {"read": len(keys) - unreadable, "unreadable": unreadable, "joint_names": list(conventions.JOINT_NAMES),
            "distance_mm": by_side, "uv": {"grid": grid.astype(int).tolist(), "samples": len(uv),
                                           "joints": int(len(pts))}}


# --- one output ---------------------------------------------------------------------------
def output_stats(out, edges: dict | None = None, samples: int = 0, _loaded=None, _derived_values=None) -> dict:
    """Every number of one output's report. ``edges``: bin edges by quantity (default: fitted
    to this output alone); ``samples``: how many samples to read from the shards for the joint
    distributions (0: the index and manifest only)."""
    manifest, table, output = _loaded or _load(out)
    derived = _derived(table) if _derived_values is None else _derived_values
    edges = edges or shared_edges([derived])
    cols = set(table.column_names)
    n = table.num_rows if "key" in cols else 0
    if "id_columns" in manifest:
        typed = {**manifest["id_columns"], **manifest.get("index_columns", {})}
        id_cols = [c for c, t in typed.items() if t == "string"]
    else:  # an output written before manifests named their columns
        id_cols = [c for c in cols if c not in schema.SUMMARY_COLUMNS
                   and c not in ("key", "plan_index", "source_index", "shard")]
    categorical = [c for c in id_cols if c in cols and c != "frame"]
    for c in ("object_id", "side"):
        if c in cols and c not in categorical:
            categorical.append(c)
    labels = manifest.get("id_labels", {})
    raw_counts = {c: _counts(table.column(c)) for c in categorical}
    counts = {c: {labels.get(c, {}).get(k, k): v for k, v in vals.items()} for c, vals in raw_counts.items()}
    flags = {f: ((pc.sum(table.column(f)).as_py() or 0) / n if n else 0.0) for f in schema.FLAGS if f in cols}
    hists = {k: histogram(v, edges[k]) for k, v in derived.items() if k in edges and k not in POSE_HISTOGRAMS}
    hists.update({k: histogram(derived[k], edges[k]) for k in POSE_HISTOGRAMS if k in edges})
    side = table.column("side").to_pylist() if "side" in cols else [None] * n
    side = np.asarray(["" if s is None else s for s in side], dtype=object)
    by_side = {k: {s: histogram(derived[k][side == s], edges[k]) for s in SIDES if (side == s).any()}
               for k in POSE_HISTOGRAMS if k in edges and len(derived[k]) == n}
    u, v = _numbers(table, "wrist_u"), _numbers(table, "wrist_v")
    if len(u) != len(v):  # one of the two columns missing
        u = v = np.zeros(0)
    both = ~(np.isnan(u) | np.isnan(v))
    u, v = u[both], v[both]
    grid = np.histogram2d(v, u, bins=WRIST_GRID, range=[[0, 1], [0, 1]])[0] \
        if len(u) else np.zeros((WRIST_GRID, WRIST_GRID))
    contact = [f["params"]["contact_mm"] for f in manifest.get("filters", [])
               if isinstance(f.get("params"), dict) and "contact_mm" in f["params"]]
    notes = list(manifest.get("warnings", []))
    official = manifest.get("official_size")
    if official and n != official:
        notes.insert(0, f"{n:,} samples, the official split has {official:,} ({n - official:+,}): "
                        "statistics of a partial tree")
    shards = manifest.get("shards", [])
    total_bytes = sum(s["bytes"] for s in shards)
    options = manifest.get("options", {}).get("options", {}) if isinstance(manifest.get("options"), dict) else {}
    picked = sampled_keys(table, samples)
    return {
        "dir": str(out), "label": label(manifest, out), "dataset": manifest.get("dataset"),
        "dataset_version": manifest.get("dataset_version"),
        "browse_label": output_label(manifest.get("dataset"), manifest.get("preset")),
        "preset": manifest.get("preset"), "official_size": manifest.get("official_size"),
        "source_root": manifest.get("source_root"), "tool_version": manifest.get("tool_version"),
        "mano_files": bool(options.get("mano_files")), "mano_capable": _mano_capable(manifest.get("dataset")),
        "index_columns": sorted(cols), "samples": n, "counts_summary": manifest.get("counts", {}), "funnel": manifest.get("filters", []),
        "counts": counts, "count_values": {c: {labels.get(c, {}).get(k, k): k for k in vals}
                                           for c, vals in raw_counts.items()},
        "flags": flags, "histograms": hists, "by_side": by_side, "notes": notes,
        "wrist_uv": {"grid": grid.astype(int).tolist(), "n": int(len(u)),
                     "outside": int((~((u >= 0) & (u <= 1) & (v >= 0) & (v <= 1))).sum())},
        "joints": joint_stats(output, picked) if picked else None, "sampled_keys": picked,
        "contact_mm": contact[0] if contact else None,
        "shards": {"count": len(shards), "pattern": manifest.get("shard_pattern"), "samples": [s["samples"] for s in shards],
                   "bytes": [s["bytes"] for s in shards], "total_bytes": total_bytes,
                   "bytes_per_sample": (total_bytes / n) if n else None},
    }


def all_stats(dirs, samples: int = 0) -> list[dict]:
    """The statistics of several outputs, with shared bin edges."""
    loaded = [_load(d) for d in dirs]
    deriveds = [_derived(t) for _, t, _ in loaded]  # once each: for the shared edges and the histograms
    edges = shared_edges(deriveds)
    return [output_stats(d, edges, samples, _loaded=ld, _derived_values=dv) for d, ld, dv in zip(dirs, loaded, deriveds)]


def _mano_capable(dataset) -> bool:
    """Whether the dataset's converter computes hand vertices from MANO files (``--mano-dir``)."""
    from hodata.sources import SOURCES

    return bool(getattr(SOURCES.get(dataset), "mano_capable", False))


def flag_reason(stats: dict, flag: str) -> str | None:
    """Why an output has none of ``flag`` (None when it has some)."""
    if stats["flags"].get(flag, 0.0) > 0 or not stats["samples"]:
        return None
    if flag == "has_hand_verts" and stats["mano_capable"] and not stats["mano_files"]:
        return "converted without MANO files (--mano-dir): the hand vertices are computed from them"
    if flag == "has_mano":
        return "no MANO parameters in this source's annotations"
    return "none of this output's samples has it (see the data card)"
