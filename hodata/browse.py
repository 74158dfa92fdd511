"""``hodata browse``: an interactive sample browser for one or more outputs.

Two forms, the same pages:

* ``hodata browse OUT [OUT ...] --out SITE`` writes a static site that works offline from
  ``file://`` (no network at view time): ``index.html`` (the sample table of every index row:
  filters, sort, paging, the filter state in the URL) and ``sample.html`` (one sample: the stored
  image with switchable overlays, its identifiers, tags and arrays, previous / next within the
  filter). Sample views are written for ``--samples`` rows spread evenly over the table (default
  500); the table itself always lists every row.
* ``hodata browse OUT --serve [--port P]`` serves the same pages from 127.0.0.1 and reads each
  sample from its shard when it is asked for, so every row has its view whatever the size of
  the output (outputs on object storage read through the shard cache).

Data reach the pages as JavaScript files (``rows.js``, ``samples/N.js``) rather than JSON
fetched by the page: a browser refuses ``fetch`` from ``file://`` pages but runs their scripts.
The table is stored by column — strings as a list of distinct values and a code per row — so a
500,000-row output stays a few tens of MB and filters in well under a second.

What a sample view draws, all in the stored image's pixels: the 21 joints (projected from the
3D joints with the sample's K when present, else the stored 2D joints) and the bones in finger
colours as ``hodata inspect`` draws them, the hand vertices, the object surface points (the
object table's points under the sample's object pose), the hand box and the crop the loader
makes (``geometry.crop_box``, 2.2 x the box's longer side).
"""

from __future__ import annotations

import http.server
import json
import math
import shutil
import threading
from importlib import resources
from pathlib import Path

import numpy as np

from hodata import geometry
from hodata.conventions import BONES, JOINT_NAMES
from hodata.errors import UsageError
from hodata.output import Output
from hodata.visualize import evenly_spaced, object_points_in_image, output_label

STATIC = ("index.html", "sample.html", "browse.js", "browse.css")
# index columns that are bookkeeping, not something to filter by
HIDDEN_COLUMNS = {"plan_index", "source_index"}
FINGER_COLOURS = ["#ff3c3c", "#3cc83c", "#5050ff", "#c83cc8", "#ffa000"]  # thumb .. little (inspect's, in RGB)
MAX_SCENE_FACES = 3000  # object mesh faces drawn in the 3D view (more are thinned evenly)


def _static(name: str) -> bytes:
    return resources.files("hodata").joinpath("browse_static", name).read_bytes()


def _label(out: Output) -> str:
    return output_label(out.dataset, out.preset)


def table(outputs: list[Output]) -> tuple[dict, list[tuple[Output, str]]]:
    """Every index row of every output, by column: ({"columns": [{name, kind, values | dict+codes}],
    "n": rows, "title": ...}, the (output, key) of each row, in the table's order). kind: "str"
    (dictionary-coded), "num" (numbers, null for NaN) or "bool"."""
    tables = [(o, o.index()) for o in outputs]
    names: list[str] = ["output"]
    for _, t in tables:
        names += [c for c in t.column_names if c not in names and c not in HIDDEN_COLUMNS]
    cols = []
    for name in names:
        values: list = []
        for o, t in tables:
            if name == "output":
                values += [_label(o)] * t.num_rows
            elif name in t.column_names:
                values += t.column(name).to_pylist()
            else:
                values += [None] * t.num_rows
        present = [v for v in values if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            cols.append({"name": name, "kind": "bool", "values": [None if v is None else int(v) for v in values]})
        elif present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            cols.append({"name": name, "kind": "num",
                         "values": [None if v is None or (isinstance(v, float) and not math.isfinite(v))
                                    else (round(v, 4) if isinstance(v, float) else v) for v in values]})
        else:
            words = sorted({str(v) for v in present})
            code = {w: i for i, w in enumerate(words)}
            cols.append({"name": name, "kind": "str", "dict": words,
                         "codes": [-1 if v is None else code[str(v)] for v in values]})
    rows = [(o, k) for o, t in tables for k in t.column("key").to_pylist()]
    return {"columns": cols, "n": len(rows), "title": ", ".join(_label(o) for o in outputs)}, rows


def _finite(a) -> list | None:
    a = np.asarray(a, np.float64)
    return np.round(a, 3).tolist() if a.size and np.isfinite(a).all() else None


def sample_view(out: Output, key: str) -> tuple[dict, bytes, str]:
    """(view data, image bytes, image format) of one sample: identifiers, tags, flags, every
    array (for the values on demand) and the overlays in image pixels."""
    s = out.sample(key)
    a = s.arrays
    K = a["intrinsics"].astype(np.float64)
    j3 = a["joints3d"].astype(np.float64)
    joints = geometry.project(j3, K) if np.isfinite(j3).all() else a["joints2d"].astype(np.float64)
    overlays: dict = {"joints": _finite(joints), "bones": [list(b) for b in BONES], "finger_colours": FINGER_COLOURS}
    verts = a.get("hand_verts")
    if verts is not None and s.flags.get("has_hand_verts") and np.isfinite(verts).all():
        overlays["hand_verts"] = _finite(geometry.project(verts.astype(np.float64), K))
    objs = out.objects()
    uv_obj = object_points_in_image(s, objs)
    if uv_obj is not None:
        overlays["object_points"] = _finite(uv_obj) if len(uv_obj) else None
    box = a["hand_bbox"]
    if np.isfinite(box).all():
        overlays["hand_box"] = _finite(box)
        overlays["crop"] = _finite(geometry.crop_box(box))
    # the 3D view: everything in the sample's camera frame (metres), exactly as stored — a left
    # hand stays a left hand (only the loader mirrors, when it makes a crop)
    scene: dict = {"K": _finite(K), "joints": _finite(j3) if np.isfinite(j3).all() else None}
    if "hand_verts" in overlays:
        scene["hand_verts"] = _finite(verts)
    if objs is not None and s.flags.get("has_obj_pose") and s.object_id in objs:
        v, f, _ = objs.get(s.object_id)
        f = np.asarray(f)[:: max(1, -(-len(f) // MAX_SCENE_FACES))]  # every k-th face: a bounded page
        scene["object"] = {"verts": _finite(geometry.transform_points(a["obj_pose"], v)),
                           "faces": np.asarray(f, np.int64).tolist()}
    arrays = {k: (np.asarray(v).tolist() if np.asarray(v).size <= 64 * 3 else
                  {"shape": list(np.shape(v)), "first rows": np.asarray(v)[:8].tolist()})
              for k, v in sorted(a.items())}
    meta = s.meta()
    view = {"key": s.key, "output": _label(out), "side": s.side, "object_id": s.object_id, "ids": s.ids,
            "width": s.width, "height": s.height, "image_format": s.image_format,
            "conventions": meta.get("conventions") or meta.get("mano_convention"), "flags": s.flags,
            "joint_names": list(JOINT_NAMES), "overlays": overlays, "scene": scene, "arrays": _jsonable(arrays)}
    return view, s.image, s.image_format


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return _jsonable(x.item())
    return x


def _js(var: str, data) -> bytes:
    # "</" cannot end the script early: the data are a script of their own, but keep them inert anyway
    return f"window.{var} = {json.dumps(data, separators=(',', ':'), allow_nan=False)};\n".replace("</", "<\\/").encode()


def _sample_files(view: dict, image: bytes, fmt: str, i: int) -> dict[str, bytes]:
    name = f"samples/{i}.{fmt}"
    view = dict(view, image=name.split("/", 1)[1])
    return {f"samples/{i}.js": _js("HODATA_SAMPLE", view), name: image}


def open_outputs(dirs) -> list[Output]:
    outs = [Output.open(d) for d in dirs]
    if not outs:
        raise UsageError("browse: give at least one output")
    return outs


def build_site(dirs, dest, samples: int = 500) -> dict:
    """Write the static site into ``dest``; returns {"rows": n, "views": m}."""
    outputs = open_outputs(dirs)
    dest = Path(dest)
    if dest.exists() and any(dest.iterdir()) and not (dest / "rows.js").is_file():
        raise UsageError(f"--out {dest}: not empty and not a browse site; give a new folder")
    data, rows = table(outputs)
    n = len(rows)
    chosen = evenly_spaced(n, samples)
    if (dest / "samples").is_dir():
        shutil.rmtree(dest / "samples")
    (dest / "samples").mkdir(parents=True, exist_ok=True)
    for i in chosen:
        out, key = rows[i]
        view, image, fmt = sample_view(out, key)
        for rel, body in _sample_files(view, image, fmt, i).items():
            (dest / rel).write_bytes(body)
    data["views"] = chosen
    (dest / "rows.js").write_bytes(_js("HODATA_ROWS", data))
    for name in STATIC:
        (dest / name).write_bytes(_static(name))
    return {"rows": n, "views": len(chosen), "index": dest / "index.html"}


class _Handler(http.server.BaseHTTPRequestHandler):
    site: dict  # set per server: rows (list of (Output, key)), rows_js (bytes)

    def do_GET(self):  # noqa: N802 - the http.server name
        path = self.path.split("?", 1)[0].split("#", 1)[0].lstrip("/") or "index.html"
        try:
            body, ctype = self._get(path)
        except KeyError:
            self.send_error(404, "not here")
            return
        except UsageError as e:
            self.send_error(500, str(e)[:200])
            return
        self.send_response(200)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _get(self, path: str):
        types = {"html": "text/html; charset=utf-8", "js": "text/javascript; charset=utf-8", "css": "text/css",
                 "jpg": "image/jpeg", "png": "image/png"}
        if path in STATIC:
            return _static(path), types[path.rsplit(".", 1)[1]]
        if path == "rows.js":
            return self.site["rows_js"], types["js"]
        if path.startswith("samples/"):
            stem, _, ext = path[len("samples/"):].partition(".")
            if not stem.isdigit() or int(stem) >= len(self.site["rows"]):
                raise KeyError(path)
            out, key = self.site["rows"][int(stem)]
            view, image, fmt = sample_view(out, key)
            files = _sample_files(view, image, fmt, int(stem))
            if path not in files:
                raise KeyError(path)
            return files[path], types[ext]
        raise KeyError(path)

    def log_message(self, fmt, *args):  # quiet: one line per page would drown the console
        pass


def serve(dirs, port: int = 8765, host: str = "127.0.0.1", ready: threading.Event | None = None):
    """Serve the browser for ``dirs`` until interrupted (every row has its view)."""
    outputs = open_outputs(dirs)
    data, rows = table(outputs)
    data["views"] = "all"
    handler = type("Handler", (_Handler,), {"site": {"rows": rows, "rows_js": _js("HODATA_ROWS", data)}})
    server = http.server.ThreadingHTTPServer((host, port), handler)
    print(f"[browse] {len(rows)} samples of {data['title']} at http://{host}:{server.server_port}/ "
          "(Ctrl-C stops)", flush=True)
    if ready is not None:
        ready.port = server.server_port
        ready.server = server
        ready.set()
    try:
        server.serve_forever()
    finally:
        server.server_close()
