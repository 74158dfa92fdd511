"""``hodata stats``: dataset statistics from outputs' ``index.parquet`` and ``manifest.json``
only (never the tars, so it is quick on the full datasets).

Writes ``stats.json`` (every number shown), one PNG per plot and a self-contained
``report.html`` (plots embedded as data URIs). Several outputs are shown side by side.
Dataset-agnostic: categorical columns are the output's identifier columns plus side and object.
"""

from __future__ import annotations

import base64
import html
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from hodata import remote, schema
from hodata.errors import UsageError

# Categorical columns with at most this many values get a bar plot (all go into stats.json).
MAX_BAR_CATEGORIES = 60
HISTOGRAMS = {  # name: (caption, unit, bin edges); values outside the edges are counted, not clipped
    "hand_obj_dist_mm": ("Hand–object minimum distance (21 joints to the posed object vertices)", "mm",
                         np.linspace(0, 100, 51)),
    "wrist_z": ("Hand depth (z of the wrist in the camera frame)", "m", np.linspace(0, 2.0, 41)),
    "hand_box_px": ("2D hand box size (longer side)", "px", np.linspace(0, 800, 41)),
    "joints_in_image": ("Joints inside the image", "joints", np.arange(-0.5, 22, 1.0)),
    "hand_azimuth_deg": ("Viewpoint: hand direction azimuth (wrist → middle MCP; 0 = away from the camera)", "°",
                         np.linspace(-180, 180, 37)),
    "hand_elevation_deg": ("Viewpoint: hand direction elevation (+90 = up in the image)", "°",
                           np.linspace(-90, 90, 37)),
    "palm_view_deg": ("Viewpoint: palm normal to camera angle (0 = palm faces the camera)", "°",
                      np.linspace(0, 180, 37)),
    "finger_flexion_deg": ("Articulation: finger flexion (MCP + PIP + DIP bend, mean over fingers)", "°",
                           np.linspace(0, 270, 55)),
    "image_kb": ("Image bytes per sample", "kB", None),
}
# Plotted only for outputs whose index has them (ObMan's GraspIt metrics).
OPTIONAL_HISTOGRAMS = {
    "grasp_quality": ("Grasp quality (GraspIt)", "", None),
    "grasp_epsilon": ("Grasp epsilon quality (GraspIt)", "", None),
    "grasp_volume": ("Grasp volume quality (GraspIt)", "", None),
}
WRIST_GRID = 20  # cells per side of the wrist-position heatmap


def _load(out: Path) -> tuple[dict, pa.Table]:
    """The manifest and the index as an Arrow table: columns stay columnar (numbers as numpy
    arrays below), so the statistics of a 500,000-sample output need tens of MB, not a Python
    object per value."""
    from hodata.output import Output

    o = Output.open(out, require_shards=False)
    return o.manifest, o.index()


def _numbers(table, name: str) -> np.ndarray:
    """A column as float64, NaN where null (empty when the index lacks the column)."""
    if name not in table.column_names:
        return np.zeros(0)
    return np.asarray(table.column(name).cast(pa.float64()).to_numpy(), dtype=np.float64)


def _label(manifest: dict, out: Path) -> str:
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


def _hist(values, edges) -> dict:
    """Counts in the bins; values outside the edges are counted as ``below`` / ``above`` (never
    folded into the end bins) and missing values (null, NaN) as ``missing``."""
    values = np.asarray(values, dtype=np.float64)  # None -> NaN
    a = values[np.isfinite(values)]
    if edges is None:
        lo = min(0.0, float(a.min())) if len(a) else 0.0
        hi = float(a.max()) if len(a) else 1.0
        edges = np.linspace(lo, hi + 1e-9 + 1e-4 * abs(hi - lo), 41)
    edges = np.asarray(edges, np.float64)
    inside = a[(a >= edges[0]) & (a <= edges[-1])]
    counts, _ = np.histogram(inside, bins=edges)
    return {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts], "n": int(len(a)),
            "missing": len(values) - int(len(a)), "below": int((a < edges[0]).sum()),
            "above": int((a > edges[-1]).sum()),
            "mean": float(a.mean()) if len(a) else None, "median": float(np.median(a)) if len(a) else None,
            "min": float(a.min()) if len(a) else None, "max": float(a.max()) if len(a) else None}


def output_stats(out: Path) -> dict:
    """Every number of one output's report."""
    manifest, table = _load(out)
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
    counts = {c: _counts(table.column(c)) for c in categorical}
    flags = {f: ((pc.sum(table.column(f)).as_py() or 0) / n if n else 0.0) for f in schema.FLAGS if f in cols}
    derived = {
        "hand_obj_dist_mm": _numbers(table, "hand_obj_dist_mm"),
        "wrist_z": _numbers(table, "wrist_z"),
        "hand_box_px": np.maximum(_numbers(table, "hand_bbox_w"), _numbers(table, "hand_bbox_h")),  # NaN if either is
        "joints_in_image": np.where(_numbers(table, "has_hand2d") == 1, _numbers(table, "joints_in_image"), np.nan)
        if "joints_in_image" in cols and "has_hand2d" in cols else np.zeros(0),
        "image_kb": _numbers(table, "image_bytes") / 1000.0,
        **{k: _numbers(table, k) for k in ("hand_azimuth_deg", "hand_elevation_deg", "palm_view_deg",
                                          "finger_flexion_deg")},
    }
    hists = {k: _hist(v, HISTOGRAMS[k][2]) for k, v in derived.items()}
    hists.update({k: _hist(_numbers(table, k), edges) for k, (_, _, edges) in OPTIONAL_HISTOGRAMS.items()
                  if k in cols})
    labels = manifest.get("id_labels", {})
    counts = {c: {labels.get(c, {}).get(k, k): v for k, v in vals.items()} for c, vals in counts.items()}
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
    return {
        "dir": str(out), "label": _label(manifest, out), "dataset": manifest.get("dataset"),
        "dataset_version": manifest.get("dataset_version"),
        "preset": manifest.get("preset"), "official_size": manifest.get("official_size"),
        "samples": n, "counts_summary": manifest.get("counts", {}), "funnel": manifest.get("filters", []),
        "counts": counts, "flags": flags, "histograms": hists, "notes": notes,
        "wrist_uv": {"grid": grid.astype(int).tolist(), "n": int(len(u)),
                     "outside": int((~((u >= 0) & (u <= 1) & (v >= 0) & (v <= 1))).sum())},
        "contact_mm": contact[0] if contact else None,
        "shards": {"count": len(shards), "pattern": manifest.get("shard_pattern"), "samples": [s["samples"] for s in shards],
                   "bytes": [s["bytes"] for s in shards], "total_bytes": total_bytes,
                   "bytes_per_sample": (total_bytes / n) if n else None},
    }


# --- plots ----------------------------------------------------------------------------------
def _plt():
    try:
        import matplotlib
    except ImportError:
        raise UsageError("hodata stats needs matplotlib: pip install 'hodata[report]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    # Fixed metadata so the same stats give the same PNG bytes.
    fig.savefig(path, dpi=90, bbox_inches="tight", metadata={"Software": None})
    _plt().close(fig)
    return path


def _grouped_bars(ax, categories, series: dict[str, list[float]]):
    width = 0.8 / max(1, len(series))
    x = np.arange(len(categories))
    for i, (label, vals) in enumerate(series.items()):
        ax.bar(x + i * width - 0.4 + width / 2, vals, width, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels(categories, rotation=60, ha="right", fontsize=7)
    if len(series) > 1:
        _legend(ax)


def _legend(ax):
    """The legend beside the axes, never over the data."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


CAPTIONS = {"samples": "Samples per output", "funnel": "Filter funnel: samples after each stage",
            "validity": "Annotation validity rates", "shards": "Samples and MB per shard",
            "wrist_uv": "Wrist position in the image (fraction of width / height)"}


def caption(name: str) -> str:
    if name in CAPTIONS:
        return CAPTIONS[name]
    if name in HISTOGRAMS or name in OPTIONAL_HISTOGRAMS:
        return {**HISTOGRAMS, **OPTIONAL_HISTOGRAMS}[name][0]
    return f"Samples per {name[4:]}" if name.startswith("per_") else name


def make_plots(stats: list[dict], out_dir: Path) -> dict[str, Path]:
    plt = _plt()
    plots: dict[str, Path] = {}
    labels = [s["label"] for s in stats]

    fig, ax = plt.subplots(figsize=(6, 3))
    ax.bar(labels, [s["samples"] for s in stats], color="tab:blue")
    ax.set_ylabel("samples")
    ax.set_title("samples per output")
    ax.tick_params(axis="x", labelrotation=30, labelsize=7)
    plots["samples"] = _save(fig, out_dir / "samples.png")

    stages = []
    for s in stats:
        for f in s["funnel"]:
            if f["stage"] not in stages:
                stages.append(f["stage"])
    fig, ax = plt.subplots(figsize=(6, 3))
    _grouped_bars(ax, stages, {s["label"]: [next((f["count"] for f in s["funnel"] if f["stage"] == st), 0)
                                            for st in stages] for s in stats})
    ax.set_ylabel("samples after the stage")
    ax.set_title("filter funnel")
    plots["funnel"] = _save(fig, out_dir / "funnel.png")

    flags = list(schema.FLAGS)
    fig, ax = plt.subplots(figsize=(6, 3))
    _grouped_bars(ax, flags, {s["label"]: [s["flags"].get(f, 0.0) for f in flags] for s in stats})
    ax.set_ylim(0, 1.05)
    ax.set_title("annotation validity rates")
    plots["validity"] = _save(fig, out_dir / "validity.png")

    optional = [k for k in OPTIONAL_HISTOGRAMS if any(k in st["histograms"] for st in stats)]
    for name in [*HISTOGRAMS, *optional]:
        title, unit, _ = {**HISTOGRAMS, **OPTIONAL_HISTOGRAMS}[name]
        fig, ax = plt.subplots(figsize=(6.5, 3))
        notes = []
        for s in stats:
            h = s["histograms"].get(name)
            if h is None:
                continue
            if h["n"]:
                e = np.asarray(h["edges"])
                c = np.asarray(h["counts"], float) / h["n"]
                ax.step(e[:-1], c, where="post", label=s["label"])
            extra = [f"{h[k]:,} {w}" for k, w in (("missing", "missing"), ("below", "below the range"),
                                                    ("above", "above the range")) if h.get(k)]
            if extra:
                notes.append(f"{s['label']}: " + ", ".join(extra))
        if name == "hand_obj_dist_mm":
            for t in sorted({st["contact_mm"] for st in stats if st.get("contact_mm")}):
                ax.axvline(t, color="tab:red", linestyle="--", linewidth=1, label=f"--contact-mm {t:g}")
        ax.set_xlabel(unit)
        ax.set_ylabel("fraction of samples")
        ax.set_title(title, fontsize=9)
        if notes:
            ax.text(0.99, 0.97, "\n".join(notes), transform=ax.transAxes, ha="right", va="top", fontsize=6,
                    color="0.3")
        if len(stats) > 1 or name == "hand_obj_dist_mm":
            _legend(ax)
        plots[name] = _save(fig, out_dir / f"{name}.png")

    fig, axes = plt.subplots(1, len(stats), figsize=(3.2 * len(stats) + 0.8, 3), squeeze=False)
    for ax, s in zip(axes[0], stats):
        im = ax.imshow(np.asarray(s["wrist_uv"]["grid"]), extent=(0, 1, 1, 0), cmap="viridis")
        ax.set_title(f"{s['label']} (n = {s['wrist_uv']['n']:,})", fontsize=8)
        ax.set_xlabel("u / width")
        ax.set_ylabel("v / height")
        fig.colorbar(im, ax=ax, fraction=0.046, label="samples")
    plots["wrist_uv"] = _save(fig, out_dir / "wrist_uv.png")

    columns = []
    for s in stats:
        for c, vals in s["counts"].items():
            if c not in columns and len(vals) <= MAX_BAR_CATEGORIES:
                columns.append(c)
    for c in columns:
        cats = sorted({k for s in stats for k in s["counts"].get(c, {})})
        if len(cats) > MAX_BAR_CATEGORIES:
            continue
        fig, ax = plt.subplots(figsize=(max(6, 0.18 * len(cats)), 3))
        _grouped_bars(ax, cats, {s["label"]: [s["counts"].get(c, {}).get(k, 0) for k in cats] for s in stats})
        ax.set_ylabel("samples")
        ax.set_title(f"samples per {c}")
        plots[f"per_{c}"] = _save(fig, out_dir / f"per_{c}.png")

    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for s in stats:
        axes[0].plot(s["shards"]["samples"], marker=".", label=s["label"])
        axes[1].plot(np.asarray(s["shards"]["bytes"]) / 1e6, marker=".", label=s["label"])
    axes[0].set_title("samples per shard")
    axes[1].set_title("MB per shard")
    axes[0].set_xlabel("shard")
    axes[1].set_xlabel("shard")
    plots["shards"] = _save(fig, out_dir / "shards.png")
    return plots


def _html(stats: list[dict], plots: dict[str, Path]) -> str:
    rows = []
    for s in stats:
        c = s["counts_summary"]
        bps = s["shards"]["bytes_per_sample"]
        rows.append("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in (
            s["label"], s["samples"], s["official_size"] or "–", c.get("rejected", 0), s["shards"]["count"],
            f"{s['shards']['total_bytes'] / 1e6:.1f}", f"{bps / 1000:.1f}" if bps else "–")) + "</tr>")
    funnel = []
    for s in stats:
        stages = " → ".join(f"{html.escape(f['stage'])} {f['count']:,}" for f in s["funnel"])
        funnel.append(f"<li><b>{html.escape(s['label'])}</b>: {stages}</li>")
    imgs = []
    for name, path in plots.items():
        data = base64.b64encode(Path(path).read_bytes()).decode()
        imgs.append(f'<figure><img alt="{html.escape(caption(name))}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{html.escape(caption(name))}</figcaption></figure>")
    notes = [f"<li><b>{html.escape(s['label'])}</b>: {html.escape(n)}</li>" for s in stats for n in s["notes"]]
    return ("<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>hodata statistics</title>"
            "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
            "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}figure{display:inline-block;margin:8px}"
            "img{max-width:620px}</style></head><body>\n<h1>hodata dataset statistics</h1>\n"
            "<table><tr><th>output</th><th>samples</th><th>official size</th><th>rejected</th><th>shards</th>"
            "<th>MB</th><th>kB / sample</th></tr>\n" + "\n".join(rows) + "</table>\n"
            + ("<h2>Notes</h2><ul class='notes'>" + "".join(notes) + "</ul>\n" if notes else "") +
            "<h2>Filter funnel</h2><ul>" + "".join(funnel) + "</ul>\n<h2>Plots</h2>\n" + "\n".join(imgs) +
            "\n<p>Every number is in stats.json next to this file.</p></body></html>\n")


def build_report(dirs, out_dir) -> dict:
    """Statistics of one or more outputs into ``out_dir``; returns the stats dict."""
    if not dirs:
        raise UsageError("stats: give at least one output directory")
    stats = [output_stats(d if remote.is_url(str(d)) else Path(d)) for d in dirs]
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out {out}: not writable ({e.strerror})") from None
    plots = make_plots(stats, out)
    doc = {"outputs": stats, "plots": {k: p.name for k, p in plots.items()}}
    (out / "stats.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    (out / "report.html").write_text(_html(stats, plots))
    return doc
