"""The figures of ``hodata stats``: one PNG per figure, from the numbers of ``numbers.py`` only.

One look throughout: counts with thousands separators, fractions as percentages, legends beside
the axes (never over the data), axis ranges from the data (``numbers.fitted_edges``), the same
colour for an output in every figure and, in the viewpoint plots, right hands solid and left
hands dashed.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from hodata import schema
from hodata.conventions import JOINT_NAMES
from hodata.errors import UsageError
from hodata.report.numbers import ALL_HISTOGRAMS, HISTOGRAMS, MAX_BAR_CATEGORIES, OPTIONAL_HISTOGRAMS, \
    POSE_HISTOGRAMS, SIDES, flag_reason

# Finger colours as in `hodata inspect` (its BGR tuples, here as RGB 0..1); the wrist grey.
FINGER_RGB = [(1.0, 0.24, 0.24), (0.24, 0.78, 0.24), (0.31, 0.31, 1.0), (0.78, 0.24, 0.78), (1.0, 0.63, 0.0)]
SIDE_STYLE = {"right": "-", "left": "--"}

CAPTIONS = {"samples": "Samples per output", "funnel": "Filter funnel: samples after each stage",
            "validity": "Annotation validity rates", "shards": "Samples and MB per shard",
            "wrist_uv": "Wrist position in the image (share of each output's samples per cell)",
            "joints_distance": "Joint positions: distance of each joint from the wrist (sampled)",
            "joints_uv": "Joint positions: all 21 joints in the image (sampled)"}


def caption(name: str, stats: list[dict] | None = None) -> str:
    """The caption (and the image's alt text) of figure ``name``."""
    if name in CAPTIONS:
        return CAPTIONS[name]
    if name in ALL_HISTOGRAMS:
        return ALL_HISTOGRAMS[name][0]
    if name.startswith("grid_"):
        i = int(name[5:])
        which = stats[i]["label"] if stats else f"output {i + 1}"
        return f"Sample grid: {which} (drawn as hodata inspect draws them)"
    return f"Samples per {name[4:]}" if name.startswith("per_") else name


def _plt():
    try:
        import matplotlib
    except ImportError:
        raise UsageError("hodata stats needs matplotlib: pip install 'hodata[report]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure(w: float, h: float, ncols: int = 1):
    fig, axes = _plt().subplots(1, ncols, figsize=(w, h), squeeze=False, layout="constrained")
    return fig, axes[0]


def _save(fig, path: Path) -> Path:
    # Fixed metadata so the same stats give the same PNG bytes.
    fig.savefig(path, dpi=90, metadata={"Software": None})
    _plt().close(fig)
    return path


def _thousands(axis):
    from matplotlib.ticker import FuncFormatter

    axis.set_major_formatter(FuncFormatter(lambda x, _: f"{x:,.0f}"))


def _percent(axis, decimals=0):
    from matplotlib.ticker import PercentFormatter

    axis.set_major_formatter(PercentFormatter(1.0, decimals=decimals))


def _colours(n: int) -> list:
    cycle = _plt().rcParams["axes.prop_cycle"].by_key()["color"]
    return [cycle[i % len(cycle)] for i in range(n)]


def _legend(ax):
    """The legend beside the axes, never over the data."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _slot(x, i: int, n: int):
    """Centres and width of series ``i`` of ``n`` bars side by side at categories ``x``."""
    width = 0.8 / max(1, n)
    return x + i * width - 0.4 + width / 2, width


def _grouped_bars(ax, categories, series: dict[str, list[float]], colours):
    x = np.arange(len(categories))
    for i, (name, vals) in enumerate(series.items()):
        pos, width = _slot(x, i, len(series))
        ax.bar(pos, vals, width, label=name, color=colours[i])
    ax.set_xticks(x)
    ax.set_xticklabels(categories, rotation=60, ha="right", fontsize=7)
    if len(series) > 1:
        _legend(ax)


def _outside_note(h: dict) -> str:
    return ", ".join(f"{h[k]:,} {w}" for k, w in (("missing", "missing"), ("below", "below the range"),
                                                  ("above", "above the range")) if h.get(k))


def _histogram(stats, name: str, colours, out_dir: Path) -> Path:
    title, unit, _ = ALL_HISTOGRAMS[name]
    fig, (ax,) = _figure(6.5, 3)
    notes = []
    for s, colour in zip(stats, colours):
        curves = [(s["histograms"].get(name), "-", s["label"])]
        if name in POSE_HISTOGRAMS and s["by_side"].get(name):
            curves = [(h, SIDE_STYLE[side], f"{s['label']} · {side}") for side, h in s["by_side"][name].items()]
        for h, style, text in curves:
            if h is None:
                continue
            if h["n"]:
                e = np.asarray(h["edges"])
                c = np.append(np.asarray(h["counts"], float) / h["n"], 0.0)
                ax.step(e, c, where="post", label=f"{text} (n = {h['n']:,})", color=colour, linestyle=style)
            if _outside_note(h):
                notes.append(f"{text}: {_outside_note(h)}")
    if name == "hand_obj_dist_mm":
        for t in sorted({st["contact_mm"] for st in stats if st.get("contact_mm")}):
            ax.axvline(t, color="tab:red", linestyle=":", linewidth=1, label=f"--contact-mm {t:g}")
    edges = next((s["histograms"][name]["edges"] for s in stats if name in s["histograms"]), None)
    if edges:
        ax.set_xlim(edges[0], edges[-1])
    ax.set_xlabel(unit or "value")
    ax.set_ylabel("share of samples")
    _percent(ax.yaxis)
    ax.set_ylim(bottom=0)
    ax.set_title(textwrap.fill(title, 70), fontsize=9)
    if name == "joints_in_image":
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if notes:
        ax.text(0.99, 0.97, "\n".join(notes), transform=ax.transAxes, ha="right", va="top", fontsize=6, color="0.3")
    _legend(ax)
    return _save(fig, out_dir / f"{name}.png")


def make_plots(stats: list[dict], out_dir: Path) -> dict[str, Path]:
    """Every figure into ``out_dir``; returns {name: path} in the page's order."""
    plt = _plt()
    plots: dict[str, Path] = {}
    labels = [s["label"] for s in stats]
    colours = _colours(len(stats))

    fig, (ax,) = _figure(6, 3)
    ax.bar(labels, [s["samples"] for s in stats], color=colours)
    ax.set_ylabel("samples")
    _thousands(ax.yaxis)
    ax.set_title("samples per output", fontsize=9)
    ax.tick_params(axis="x", labelrotation=30, labelsize=7)
    plots["samples"] = _save(fig, out_dir / "samples.png")

    stages = []
    for s in stats:
        for f in s["funnel"]:
            if f["stage"] not in stages:
                stages.append(f["stage"])
    fig, (ax,) = _figure(6, 3)
    _grouped_bars(ax, stages, {s["label"]: [next((f["count"] for f in s["funnel"] if f["stage"] == st), 0)
                                            for st in stages] for s in stats}, colours)
    ax.set_ylabel("samples after the stage")
    _thousands(ax.yaxis)
    ax.set_title("filter funnel", fontsize=9)
    plots["funnel"] = _save(fig, out_dir / "funnel.png")

    flags = list(schema.FLAGS)
    fig, (ax,) = _figure(7, 3.4)
    _grouped_bars(ax, flags, {s["label"]: [s["flags"].get(f, 0.0) for f in flags] for s in stats}, colours)
    for i, s in enumerate(stats):  # an empty bar says why it is empty
        for x, f in enumerate(flags):
            why = flag_reason(s, f)
            if why:
                ax.text(_slot(x, i, len(stats))[0], 0.02, "none: " + why.split(":")[0].split(" (")[0],
                        rotation=90, ha="center", va="bottom", fontsize=6, color=colours[i])
    ax.set_ylim(0, 1.05)
    _percent(ax.yaxis)
    ax.set_ylabel("samples with it")
    ax.set_title("annotation validity rates", fontsize=9)
    plots["validity"] = _save(fig, out_dir / "validity.png")

    columns = []
    for s in stats:
        for c, vals in s["counts"].items():
            if c not in columns and len(vals) <= MAX_BAR_CATEGORIES:
                columns.append(c)
    for c in columns:
        cats = sorted({k for s in stats for k in s["counts"].get(c, {})})
        if len(cats) > MAX_BAR_CATEGORIES:
            continue
        fig, (ax,) = _figure(max(6, 0.18 * len(cats) + 2), 3)
        _grouped_bars(ax, cats, {s["label"]: [s["counts"].get(c, {}).get(k, 0) for k in cats] for s in stats},
                      colours)
        ax.set_ylabel("samples")
        _thousands(ax.yaxis)
        ax.set_title(f"samples per {c}", fontsize=9)
        plots[f"per_{c}"] = _save(fig, out_dir / f"per_{c}.png")

    optional = [k for k in OPTIONAL_HISTOGRAMS if any(k in st["histograms"] for st in stats)]
    for name in [*HISTOGRAMS, *POSE_HISTOGRAMS, *optional]:
        plots[name] = _histogram(stats, name, colours, out_dir)

    sampled = [(s, c) for s, c in zip(stats, colours) if s.get("joints") and s["joints"]["distance_mm"]]
    if sampled:
        fig, (ax,) = _figure(9, 3.4)
        series = [(s, side, c) for s, c in sampled for side in SIDES if side in s["joints"]["distance_mm"]]
        x = np.arange(1, len(JOINT_NAMES))  # the wrist is 0 mm from itself
        for k, (s, side, colour) in enumerate(series):
            d = s["joints"]["distance_mm"][side]
            pos, width = _slot(x, k, len(series))
            med, q1, q3 = (np.asarray(d[p])[1:] for p in ("p50", "p25", "p75"))
            lo, hi = np.asarray(d["p5"])[1:], np.asarray(d["p95"])[1:]
            ax.vlines(pos, lo, hi, color=colour, linewidth=0.8, linestyle=SIDE_STYLE[side])
            ax.bar(pos, q3 - q1, width * 0.9, bottom=q1, color=colour, alpha=0.35 if side == "left" else 0.6,
                   label=f"{s['label']} · {side} (n = {d['n']:,})")
            ax.scatter(pos, med, s=6, color="black", zorder=3)
        for j in x:  # the finger of each joint, as in hodata inspect
            ax.axvspan(j - 0.5, j + 0.5, color=FINGER_RGB[(j - 1) // 4], alpha=0.07, linewidth=0)
        ax.set_xticks(x)
        ax.set_xticklabels(JOINT_NAMES[1:], rotation=60, ha="right", fontsize=7)
        ax.set_xlim(0.5, len(JOINT_NAMES) - 0.5)
        ax.set_ylabel("mm from the wrist")
        ax.set_title("distance from the wrist per joint: box 25–75 %, line 5–95 %, dot median", fontsize=9)
        _legend(ax)
        plots["joints_distance"] = _save(fig, out_dir / "joints_distance.png")

    for name, grids in (("wrist_uv", [(s, s["wrist_uv"]["grid"], s["wrist_uv"]["n"]) for s in stats]),
                        ("joints_uv", [(s, s["joints"]["uv"]["grid"], s["joints"]["uv"]["joints"])
                                       for s, _ in sampled])):
        if not grids:
            continue
        fig, axes = _figure(3.0 * len(grids) + 1.2, 3.1, ncols=len(grids))
        shares = [np.asarray(g, float) / max(1, np.asarray(g).sum()) for _, g, _ in grids]
        top = max(float(sh.max()) for sh in shares) or 1.0
        for ax, (s, _, n), sh in zip(axes, grids, shares):
            im = ax.imshow(sh, extent=(0, 1, 1, 0), cmap="viridis", vmin=0, vmax=top)
            what = "samples" if name == "wrist_uv" else "joints"
            ax.set_title(f"{s['label']} (n = {n:,} {what})", fontsize=8)
            ax.set_xlabel("u / width")
            ax.set_ylabel("v / height")
        bar = fig.colorbar(im, ax=list(axes), shrink=0.9, label="share per cell")  # one bar for all
        _percent(bar.ax.yaxis, decimals=1)
        plots[name] = _save(fig, out_dir / f"{name}.png")

    fig, axes = _figure(8, 3, ncols=2)
    for s, colour in zip(stats, colours):
        axes[0].plot(s["shards"]["samples"], marker=".", label=s["label"], color=colour)
        axes[1].plot(np.asarray(s["shards"]["bytes"]) / 1e6, marker=".", label=s["label"], color=colour)
    axes[0].set_title("samples per shard", fontsize=9)
    axes[1].set_title("MB per shard", fontsize=9)
    _thousands(axes[0].yaxis)
    for ax in axes:
        ax.set_xlabel("shard")
        ax.set_ylim(bottom=0)
    if len(stats) > 1:
        _legend(axes[1])
    plots["shards"] = _save(fig, out_dir / "shards.png")
    plt.close("all")
    return plots
