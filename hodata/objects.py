"""The object table: each distinct object of an output stored once.

``objects.npz`` (plain arrays, ``allow_pickle=False``) holds, for object ``i`` of ``ids``:
canonical vertices ``vertices[vertex_offsets[i]:vertex_offsets[i+1]]`` (metres, the
object's own model frame — the frame ``obj_pose`` maps from), faces likewise (indices
local to the object), and ``surface_points[i]``: a fixed number of points sampled
uniformly on the surface with a seed derived from the object id. ``objects.json`` lists
the source file and its sha256 per object and any object that failed to load.
"""

from __future__ import annotations

import io
import json
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hodata import geometry
from hodata.errors import SampleError
from hodata.files import atomic_write_bytes, cache_dir, sha256_file

DEFAULT_SURFACE_POINTS = 4096


def load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (float64, as in the file) and triangle faces of a mesh file (OBJ, PLY, ...).

    A multi-part scene is concatenated into one mesh. A ``.pkl`` is a preprocessed mesh cache
    (``{"vertices": (N, 3), "faces": (M, 3)}``, as ObMan's ``model_normalized.pkl``), opened with
    the restricted unpickler. Raises SampleError with the path.
    """
    path = Path(path)
    if not path.is_file():
        raise SampleError(f"object model missing: {path}")
    if path.suffix == ".pkl":
        from hodata import safe_pickle

        try:
            d = safe_pickle.load(path)
            v, f = np.asarray(d["vertices"], dtype=np.float64), np.asarray(d["faces"], dtype=np.int64)
        except Exception as e:  # noqa: BLE001 - unsafe, corrupt or not a mesh dict
            raise SampleError(f"object model unreadable: {path} ({type(e).__name__}: {e})") from None
    else:
        import trimesh

        try:
            mesh = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
        except Exception as e:  # noqa: BLE001 - trimesh raises many types on bad files
            raise SampleError(f"object model unreadable: {path} ({type(e).__name__}: {e})") from None
        v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
        f = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if f.ndim != 2 or f.shape[1:] != (3,) or (len(f) and (f.min() < 0 or f.max() >= len(v))):
        raise SampleError(f"object model has invalid faces: {path}")
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or len(f) == 0 or not np.isfinite(v).all():
        raise SampleError(f"object model has no usable geometry: {path}")
    return v, f


def sample_surface(vertices, faces, count: int, seed: int) -> np.ndarray:
    """``count`` points uniformly distributed over the mesh surface (area-weighted), seeded."""
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def object_seed(object_id: str, base_seed: int = 0) -> int:
    return (zlib.crc32(object_id.encode("utf-8")) ^ base_seed) & 0x7FFFFFFF


@dataclass
class ObjectTable:
    ids: list[str]
    vertices: list[np.ndarray]
    faces: list[np.ndarray]
    surface_points: np.ndarray  # (n, P, 3)
    info: dict = field(default_factory=dict)
    _trees: dict = field(default_factory=dict, repr=False)

    def __contains__(self, object_id: str) -> bool:
        return object_id in self._index

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def _index(self) -> dict[str, int]:
        idx = self.__dict__.get("_idx")
        if idx is None or len(idx) != len(self.ids):
            idx = {o: i for i, o in enumerate(self.ids)}
            self.__dict__["_idx"] = idx
        return idx

    def get(self, object_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = self._index[object_id]
        return self.vertices[i], self.faces[i], self.surface_points[i]

    def posed_vertices(self, object_id: str, pose) -> np.ndarray:
        return geometry.transform_points(pose, self.get(object_id)[0])

    def min_distance(self, object_id: str, pose, points) -> float:
        """Minimum distance (m) between camera-frame ``points`` and the posed object vertices.

        Uses a KD-tree of the canonical vertices; the points are moved into the object frame
        instead of moving every vertex. A pose may carry a uniform scale s (ObMan): distances
        in the object frame are then 1/s of those in the camera frame.
        """
        tree = self._trees.get(object_id)
        if tree is None:
            from scipy.spatial import cKDTree

            tree = self._trees[object_id] = cKDTree(self.get(object_id)[0])
        s = geometry.similarity_scale(pose)
        local = geometry.transform_points(geometry.invert_similarity(pose, s), points)
        d, _ = tree.query(local, k=1)
        return float(np.min(d)) * s

    def save(self, table_path: Path, info_path: Path) -> None:
        """Write the arrays (``.npz``) and the provenance (JSON) atomically."""
        n = len(self.ids)
        voff = np.zeros(n + 1, dtype=np.int64)
        foff = np.zeros(n + 1, dtype=np.int64)
        for i in range(n):
            voff[i + 1] = voff[i] + len(self.vertices[i])
            foff[i + 1] = foff[i] + len(self.faces[i])
        arrays = {
            "ids": np.array(self.ids, dtype=str) if n else np.zeros(0, dtype="<U1"),
            "vertex_offsets": voff,
            "vertices": (np.concatenate(self.vertices) if n else np.zeros((0, 3))).astype(np.float32),
            "face_offsets": foff,
            "faces": (np.concatenate(self.faces) if n else np.zeros((0, 3))).astype(np.int32),
            "surface_points": np.asarray(self.surface_points, dtype=np.float32).reshape(n, -1, 3) if n else np.zeros((0, 0, 3), np.float32),
        }
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(table_path, buf.getvalue())
        atomic_write_bytes(info_path, json.dumps(self.info, sort_keys=True, indent=1).encode())

    @classmethod
    def load(cls, table_path: Path, info_path: Path | None = None) -> "ObjectTable":
        with np.load(table_path, allow_pickle=False) as z:
            ids = [str(x) for x in z["ids"]]
            voff, foff = z["vertex_offsets"], z["face_offsets"]
            V, F = z["vertices"].astype(np.float64), z["faces"].astype(np.int64)
            sp = z["surface_points"].astype(np.float64)
        info = json.loads(Path(info_path).read_text()) if info_path is not None and Path(info_path).exists() else {}
        return cls(ids=ids, vertices=[V[voff[i]:voff[i + 1]] for i in range(len(ids))],
                   faces=[F[foff[i]:foff[i + 1]] for i in range(len(ids))], surface_points=sp, info=info)


CACHE_VERSION = 1


RECENTRE = ("bbox",)  # how a source's annotations expect its meshes placed (None: as in the file)


def recentred(vertices: np.ndarray, how: str | None) -> tuple[np.ndarray, np.ndarray]:
    """The vertices a source's object poses apply to, and the offset subtracted from the file's:
    ``"bbox"`` moves the axis-aligned bounding box's centre to the origin (OakInk's toolkit)."""
    if how is None:
        return vertices, np.zeros(3)
    if how != "bbox":
        raise ValueError(f"unknown re-centring {how!r} (choose from {RECENTRE})")
    centre = (vertices.min(0) + vertices.max(0)) / 2
    return vertices - centre, centre


def _load_one(args):
    object_id, path, n_points, base_seed, source_root, cache, recentre = args
    try:
        if not Path(path).is_file():
            raise SampleError(f"object model missing: {path}")
        digest = sha256_file(path)
        rel = os.path.relpath(path, source_root) if source_root else str(path)
        seed = object_seed(object_id, base_seed)
        how = f"-{recentre}" if recentre else ""
        entry = (Path(cache) / f"{digest}-{Path(path).suffix[1:]}-{n_points}-{seed}{how}-v{CACHE_VERSION}.npz"
                 if cache else None)
        hit = False
        if entry is not None and entry.is_file():
            try:
                with np.load(entry, allow_pickle=False) as z:
                    v, f, pts = z["vertices"], z["faces"], z["surface_points"]
                hit = True
            except Exception:  # noqa: BLE001 - a damaged cache entry is rebuilt
                hit = False
        if not hit:
            v, f = load_mesh(path)
            v = recentred(v, recentre)[0]
            pts = sample_surface(v, f, n_points, seed)
            if entry is not None:
                try:
                    entry.parent.mkdir(parents=True, exist_ok=True)
                    buf = io.BytesIO()
                    np.savez(buf, vertices=v, faces=f, surface_points=pts)
                    atomic_write_bytes(entry, buf.getvalue())
                except OSError:
                    pass  # caching is an optimisation; an unwritable cache is not an error
        meta = {"source": rel, "sha256": digest, "vertices": len(v), "faces": len(f)}
        if recentre:
            meta["recentred"] = recentre
        return object_id, (v, f, pts, meta), None, hit
    except SampleError as e:
        return object_id, None, str(e), False


def build(paths: dict[str, Path], *, n_points: int = DEFAULT_SURFACE_POINTS, seed: int = 0,
          pool=None, source_root: Path | None = None, cache: Path | None | str = "default",
          recentre: str | None = None) -> ObjectTable:
    """Load every object of ``paths`` (id -> model file) once, in parallel with ``pool``;
    failures are kept in ``info``. Meshes come from the cache (``files.cache_dir("objects")``:
    keyed by the file's sha256 and the sampling settings, so a changed file is never served
    stale) when their file is unchanged; ``table.cache_hits`` says how many did. ``recentre``
    (see ``recentred``) places every mesh as the source's poses expect."""
    cache = cache_dir("objects") if cache == "default" else cache
    jobs = [(oid, Path(p), n_points, seed, str(source_root) if source_root else None, str(cache) if cache else None,
             recentre) for oid, p in sorted(paths.items())]
    if pool is not None and len(jobs) > 1:
        results = list(pool.imap(_load_one, jobs, chunksize=max(1, len(jobs) // 64)))
    else:
        results = [_load_one(j) for j in jobs]
    ids, V, F, P, objects, failed = [], [], [], [], {}, {}
    hits = sum(r[3] for r in results)
    for oid, ok, err, _ in results:
        if ok is None:
            failed[oid] = err
            continue
        v, f, pts, meta = ok
        ids.append(oid)
        V.append(v)
        F.append(f)
        P.append(pts)
        objects[oid] = meta
    sp = np.stack(P) if P else np.zeros((0, n_points, 3))
    info = {"surface_points": n_points, "seed": seed, "objects": objects, "failed": failed}
    table = ObjectTable(ids=ids, vertices=V, faces=F, surface_points=sp, info=info)
    table.cache_hits = hits
    return table
