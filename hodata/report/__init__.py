"""``hodata stats``: a dataset statistics report of one or more outputs.

Writes ``stats.json`` (every number shown), one PNG per figure and a self-contained
``report.html`` (figures embedded, no network). The parts: ``numbers`` (the statistics, from
each output's index and manifest plus a few sampled shards' samples), ``plots`` (the figures)
and ``page`` (the HTML). Several outputs are shown side by side, on shared axes.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

from hodata import remote
from hodata.errors import UsageError
from hodata.report.numbers import DEFAULT_SAMPLES, all_stats, output_stats
from hodata.report.plots import caption, make_plots

__all__ = ["build_report", "output_stats", "caption"]

GRID_SAMPLES = 12  # samples drawn in each output's grid


def build_report(dirs, out_dir, *, samples: int = DEFAULT_SAMPLES, browse: str | None = None,
                 command: str | None = None) -> dict:
    """Statistics of one or more outputs into ``out_dir``; returns the stats document.
    ``samples``: samples read from each output's shards for the joint positions and the grid
    (0: index and manifest only); ``browse``: a ``hodata browse`` site of the same outputs
    (folder or URL) for the page's links into its filtered table."""
    from hodata import __version__
    from hodata.report import page

    if not dirs:
        raise UsageError("stats: give at least one output directory")
    if samples < 0:
        raise UsageError(f"--samples {samples}: give 0 or more")
    dirs = [d if remote.is_url(str(d)) else Path(d) for d in dirs]
    stats = all_stats(dirs, samples)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out {out}: not writable ({e.strerror})") from None
    plots = make_plots(stats, out)
    if samples:
        from hodata.visualize import evenly_spaced, grid_picture, write_picture

        for i, (d, s) in enumerate(zip(dirs, stats)):
            keys = s["sampled_keys"]
            if keys:  # from the shards the statistics read
                keys = [keys[j] for j in evenly_spaced(len(keys), GRID_SAMPLES)]
                plots[f"grid_{i}"] = write_picture(grid_picture(d, keys), out / f"grid_{i}.png")
        plots = {**{k: v for k, v in plots.items() if k.startswith("grid_")},
                 **{k: v for k, v in plots.items() if not k.startswith("grid_")}}
    created = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = command or "hodata stats " + " ".join(map(str, dirs))
    doc = {"tool_version": __version__, "command": command, "created": created, "outputs": stats,
           "plots": {k: p.name for k, p in plots.items()},
           "captions": {k: caption(k, stats) for k in plots}}
    (out / "stats.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    (out / "report.html").write_text(page.render(stats, plots, command=command, created=created,
                                                 version=__version__, links=page.Links(browse, out)))
    return doc
