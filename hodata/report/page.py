"""The report page of ``hodata stats``: one self-contained HTML file (figures embedded as data
URIs, no script, no network), read top to bottom as a researcher checks a dataset: what was
converted from where, how many samples, the samples themselves, then the distributions.

One number format throughout: counts with thousands separators (``1,234``), shares as
percentages with one decimal (``12.3 %``), sizes in MB / kB with one decimal.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from urllib.parse import quote

from hodata import schema
from hodata.report.numbers import ALL_HISTOGRAMS, HISTOGRAMS, MAX_BAR_CATEGORIES, OPTIONAL_HISTOGRAMS, \
    POSE_HISTOGRAMS, flag_reason
from hodata.report.plots import caption

STYLE = ("body{font-family:sans-serif;margin:2em;max-width:1400px;color:#222}"
         "table{border-collapse:collapse;margin:6px 0}td,th{border:1px solid #bbb;padding:2px 8px;text-align:right}"
         "td:first-child,th:first-child{text-align:left}th{background:#f2f2f2}"
         "figure{display:inline-block;margin:8px;vertical-align:top}figcaption{font-size:0.85em;color:#444}"
         "img{max-width:640px}.pair{display:flex;flex-wrap:wrap;align-items:flex-start;gap:12px}"
         ".scroll{max-height:360px;overflow-y:auto}.meta{color:#555;font-size:0.9em}"
         "nav ol{columns:2;font-size:0.9em}code{background:#f4f4f4;padding:0 3px}")


def count(n) -> str:
    return "–" if n is None else f"{int(n):,}"


def share(x) -> str:
    return "–" if x is None else f"{100.0 * x:.1f} %"


def size(x, unit: str) -> str:
    return "–" if x is None else f"{x:,.1f} {unit}"


def measure(x, unit: str = "") -> str:
    """A measured value: three significant digits, never an exponent, thousands separated."""
    if x is None:
        return "–"
    a = abs(x)
    text = f"{x:,.0f}" if a >= 100 else f"{x:.1f}" if a >= 10 else f"{x:.2f}" if a >= 1 else f"{x:.3f}"
    text = "0" if float(text.replace(",", "")) == 0 else text
    return f"{text} {unit}".strip() if unit and unit != "°" else f"{text}{unit}"


def _e(x) -> str:
    return html.escape(str(x))


class Links:
    """Links into ``hodata browse``'s table of the same outputs, filtered (none without a site)."""

    def __init__(self, site: str | None, report_dir: Path):
        self.base = None
        if site:
            if "://" in site:  # any URL, file:// included (remote.is_url leaves file:// out)
                self.base = site.rstrip("/") + "/index.html"
            else:  # a folder: relative to the report, so the pair can move together
                import os

                self.base = quote(os.path.relpath(Path(site).resolve() / "index.html", report_dir.resolve()))

    def href(self, stats: dict, **filters) -> str | None:
        if not self.base:
            return None
        f = {"output": stats["browse_label"], **{k: str(v) for k, v in filters.items()}}
        return f"{self.base}#{quote(json.dumps({'f': f}, separators=(',', ':')))}"

    def a(self, text: str, stats: dict, **filters) -> str:
        h = self.href(stats, **filters)
        return f'<a href="{_e(h)}">{_e(text)}</a>' if h else _e(text)


def _figure(name: str, path: Path, stats) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode()
    cap = _e(caption(name, stats))
    return f'<figure id="fig-{_e(name)}"><img alt="{cap}" src="data:image/png;base64,{data}"><figcaption>{cap}</figcaption></figure>'


def _count_table(stats: list[dict], column: str, links: Links) -> str:
    values = {}
    for s in stats:
        for k, v in s["counts"].get(column, {}).items():
            values[k] = values.get(k, 0) + v
    shown = sorted(values, key=lambda k: (-values[k], k)) if len(values) > MAX_BAR_CATEGORIES else sorted(values)
    more = len(shown) - MAX_BAR_CATEGORIES
    shown = shown[:MAX_BAR_CATEGORIES]
    head = "".join(f"<th>{_e(s['label'])}</th><th>share</th>" for s in stats)
    rows = []
    for k in shown:
        cells = []
        for s in stats:
            n = s["counts"].get(column, {}).get(k)
            raw = s["count_values"].get(column, {}).get(k, k)
            cells.append(f"<td>{links.a(count(n), s, **{column: raw}) if n else count(n)}</td>"
                         f"<td>{share(n / s['samples']) if n and s['samples'] else '–'}</td>")
        rows.append(f"<tr><td>{_e(k) if k else '(none)'}</td>{''.join(cells)}</tr>")
    tail = (f"<p>… and {more:,} more values, by count (all in stats.json).</p>" if more > 0 else "")
    return (f'<div class="scroll"><table><tr><th>{_e(column)}</th>{head}</tr>{"".join(rows)}</table></div>{tail}')


def render(stats: list[dict], plots: dict[str, Path], *, command: str, created: str, version: str,
           links: Links) -> str:
    sections: list[tuple[str, str, str]] = []  # (anchor, title, body)

    def fig(name):
        return _figure(name, plots[name], stats) if name in plots else ""

    rows = []
    for s in stats:
        c = s["counts_summary"]
        bps = s["shards"]["bytes_per_sample"]
        rows.append("<tr>" + "".join(f"<td>{v}</td>" for v in (
            links.a(s["label"], s), count(s["samples"]), count(s["official_size"]), count(c.get("rejected", 0)),
            count(s["shards"]["count"]), size(s["shards"]["total_bytes"] / 1e6, "MB"),
            size(bps / 1000 if bps else None, "kB"), _e(s["source_root"] or "–"),
            _e(s["tool_version"] or "–"))) + "</tr>")
    summary = ("<table><tr><th>output</th><th>samples</th><th>official size</th><th>rejected</th><th>shards</th>"
               "<th>size</th><th>per sample</th><th>converted from</th><th>by hodata</th></tr>"
               + "".join(rows) + "</table>")
    notes = [f"<li><b>{_e(s['label'])}</b>: {_e(n)}</li>" for s in stats for n in s["notes"]]
    if notes:
        summary += "<h3>Notes</h3><ul class='notes'>" + "".join(notes) + "</ul>"
    sections.append(("outputs", "Outputs", summary + fig("samples")))

    grids = [n for n in plots if n.startswith("grid_")]
    if grids:
        sections.append(("samples", "Samples", "<p>Evenly chosen samples with their projected joints, bones, object "
                         "points and the hand box (as <code>hodata inspect</code> draws them).</p>"
                         + "".join(fig(n) for n in grids)))

    funnel = "".join(f"<li><b>{_e(s['label'])}</b>: " + " → ".join(
        f"{_e(f['stage'])} {count(f['count'])}" for f in s["funnel"]) + "</li>" for s in stats)
    sections.append(("funnel", "Filter funnel", f"<ul>{funnel}</ul>" + fig("funnel")))

    head = "".join(f"<th>{_e(s['label'])}</th>" for s in stats)
    vrows = []
    for f in schema.FLAGS:
        cells = []
        for s in stats:
            why = flag_reason(s, f)
            rate = share(s["flags"].get(f)) if f in s["flags"] else "–"
            cells.append(f"<td>{links.a(rate, s, **{f: 'true'}) if s['flags'].get(f) else rate}"
                         + (f"<br><small>{_e(why)}</small>" if why else "") + "</td>")
        vrows.append(f"<tr><td>{f}</td>{''.join(cells)}</tr>")
    sections.append(("validity", "Annotation validity",
                     f'<div class="pair">{fig("validity")}<table><tr><th>flag</th>{head}</tr>{"".join(vrows)}</table></div>'))

    columns = []
    for s in stats:
        columns += [c for c in s["counts"] if c not in columns]
    for c in columns:
        sections.append((f"per-{c}", f"Samples per {c}", f'<div class="pair">{fig(f"per_{c}")}'
                         f"{_count_table(stats, c, links)}</div>"))

    def histograms(names):
        out = []
        for name in names:
            if name not in plots:
                continue
            extra = []
            for s in stats:
                h = s["histograms"].get(name)
                if not h or not h["n"]:
                    continue
                lo, hi = h["edges"][0], h["edges"][-1]
                unit = ALL_HISTOGRAMS[name][1]
                part = [f"median {measure(h['median'], unit)}, range {measure(h['min'], unit)} … "
                        f"{measure(h['max'], unit)}"]
                col = name if name in s["index_columns"] else None  # a derived quantity has no column to filter
                for what, n, rng in (("below", h["below"], f"..{lo:g}"), ("above", h["above"], f"{hi:g}..")):
                    if n:
                        text = f"{count(n)} {what} {measure(lo if what == 'below' else hi, unit)}"
                        part.append(links.a(text, s, **{col: rng}) if col else _e(text))
                extra.append(f"<li><b>{_e(s['label'])}</b>: {', '.join(part)}</li>")
            out.append(fig(name) + (f"<ul class='meta'>{''.join(extra)}</ul>" if extra else ""))
        return "".join(out)

    sections.append(("distributions", "Distributions", histograms([*HISTOGRAMS, *OPTIONAL_HISTOGRAMS])))
    sections.append(("viewpoint", "Viewpoint and articulation",
                     "<p>Right hands solid, left hands dashed.</p>" + histograms(POSE_HISTOGRAMS)))
    read = [f"{_e(s['label'])}: {count(s['joints']['read'])} samples read" for s in stats if s.get("joints")]
    if "joints_distance" in plots or "joints_uv" in plots:
        sections.append(("joints", "Joint positions",
                         f"<p>From evenly spaced samples read from the shards ({'; '.join(read)}).</p>"
                         + fig("joints_distance") + fig("joints_uv")))
    sections.append(("wrist", "Wrist in the image", fig("wrist_uv")))
    sections.append(("shards", "Shards", fig("shards")))

    toc = "".join(f'<li><a href="#{a}">{_e(t)}</a></li>' for a, t, _ in sections)
    body = "".join(f'<section id="{a}"><h2>{_e(t)}</h2>\n{b}\n</section>\n' for a, t, b in sections)
    sources = ", ".join(f"{_e(s['label'])} ← <code>{_e(s['source_root'] or '?')}</code>" for s in stats)
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'><title>hodata statistics: "
            + _e(", ".join(s["label"] for s in stats)) + f"</title><style>{STYLE}</style></head><body>\n"
            "<h1>hodata dataset statistics</h1>\n"
            f"<p class='meta'>hodata {_e(version)} · <code>{_e(command)}</code> · {_e(created)}<br>"
            f"sources: {sources}</p>\n<nav><ol>{toc}</ol></nav>\n{body}"
            "<p class='meta'>Every number is in stats.json next to this file.</p></body></html>\n")

