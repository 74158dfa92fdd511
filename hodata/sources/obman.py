"""ObMan (Hasson et al., CVPR 2019) in the layout of the release.

Samples are the sorted ``meta/*.pkl`` of a split (ids have gaps). Every 3D value of a meta
pickle is in the Blender camera frame; ``cam_extr = diag(1, -1, -1)`` takes it to OpenCV, once,
here. Objects are ShapeNetCore.v2 models in their normalised frame; the object pose is
``diag(cam_extr, 1) @ affine_transform``, whose 3x3 block already carries the object scale
(obman_train's loader multiplies by ``obj_scale`` a second time, which shrinks every object —
not done here).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hodata import conventions, geometry, images, schema
from hodata.errors import SampleError, UsageError
from hodata.sources.base import Candidates, CliOption, Preset, Source, SourceOptions
from hodata.sources.reading import checked_array, load_pickle_dict, read_image

IMAGE_SIZE = (256, 256)
INTRINSICS = np.array([[480.0, 0.0, 128.0], [0.0, 480.0, 128.0], [0.0, 0.0, 1.0]])
CAM_EXTR = conventions.OPENGL_TO_OPENCV  # Blender camera: y up, looking down -z
SPLITS = ("train", "val", "test")
MODEL_FILES = ("model_normalized.pkl", "model_normalized.obj")  # the preprocessed cache first

# ShapeNet synsets of the ObMan objects.
CATEGORIES = {
    "bottle": "02876657", "bowl": "02880940", "camera": "02942699", "can": "02946921", "cellphone": "02992529",
    "jar": "03593526", "knife": "03624134", "mug": "03797390", "remote": "04074963",
}
CATEGORY_OF = {v: k for k, v in CATEGORIES.items()}

PRESETS = {
    "train": Preset("train", "official train split: every meta/*.pkl of train/, sorted by id", official_size=141550),
    "val": Preset("val", "official val split: every meta/*.pkl of val/, sorted by id (about 6.4K; 6,463 is "
                         "commonly quoted, unverified)"),
    "test": Preset("test", "official test split: every meta/*.pkl of test/, sorted by id", official_size=6285),
}

REQUIRED = {"coords_3d": (21, 3), "coords_2d": (21, 2), "verts_3d": (778, 3), "hand_pose": (48,),
            "affine_transform": (4, 4)}
GRASP_SCALARS = ("grasp_quality", "grasp_epsilon", "grasp_volume", "obj_scale")
DEPTH_KEYS = ("depth_min", "depth_max")  # swapped names: *_min holds the FAR value
SEGM_HAND = (22, 24)  # rightHand, rightHandIndex1 (SMPL part index + 1)
SEGM_OBJECT = 100
_ID = re.compile(r"^(\d{8})\.pkl$")


def decode_depth(v: np.ndarray, far: float, near: float) -> np.ndarray:
    """ObMan 8-bit depth -> metres: 0 = no hit (NaN); 1 = near ... 255 = far."""
    v = np.asarray(v, dtype=np.float64)
    d = (v - 1.0) / 254.0 * (far - near) + near
    d[v == 0] = np.nan
    return d


@dataclass(frozen=True)
class ObManOptions(SourceOptions):
    shapenet_root: str | None = None  # required
    categories: tuple[str, ...] = ()  # names or synset ids on input; names, in synset order, once checked

    def check(self) -> None:
        if not self.shapenet_root:
            raise UsageError("--shapenet-root is required for obman (the ShapeNetCore.v2 folder)")
        cats = self.categories
        if isinstance(cats, str):
            cats = [c.strip() for c in cats.split(",") if c.strip()]
        unknown = [c for c in cats if c not in CATEGORIES and c not in CATEGORY_OF]
        if unknown:
            raise UsageError(f"--categories {','.join(unknown)}: unknown (choose from {', '.join(CATEGORIES)} "
                             "or their synset ids)")
        object.__setattr__(self, "categories", tuple(CATEGORY_OF[s] for s in sorted({CATEGORIES.get(c, c) for c in cats})))


class ObMan(Source):
    name = "obman"
    description = "ObMan: synthetic renders of a MANO-topology right hand grasping ShapeNet objects, 256x256"
    licence = ("ObMan licence (obtained on request from its authors) and the ShapeNet terms for the object "
               "meshes: neither may be redistributed; keep converted shards local.")
    id_columns = {"sample_id": "string"}
    index_columns = {"category": "string", "shapenet_class_id": "string", "shapenet_model_id": "string",
                     "grasp_quality": "float32", "grasp_epsilon": "float32", "grasp_volume": "float32",
                     "obj_scale": "float32"}
    PRESETS = PRESETS
    Options = ObManOptions
    extras_supported = ("depth", "seg")

    @staticmethod
    def is_root(path: Path) -> bool:
        return any((path / s / "meta").is_dir() for s in SPLITS)

    def __init__(self, root, options=None):
        super().__init__(root, options)
        if not self.is_root(self.root):
            raise self.not_a_tree("not an ObMan tree (no train/, val/ or test/ with meta/)")
        self.shapenet_root = Path(self.options.shapenet_root)
        if not self.shapenet_root.is_dir():
            raise UsageError(f"--shapenet-root {self.shapenet_root}: not a directory")
        self.synsets = [CATEGORIES[c] for c in self.options.categories]

    @classmethod
    def cli_options(cls) -> list[CliOption]:
        return [CliOption("--shapenet-root", type=Path, default=None,
                          help="ShapeNetCore.v2 folder (<synset>/<model>/models/model_normalized.obj); replaces the "
                               "absolute obj_path prefix of the meta files"),
                CliOption("--categories", default="",
                          help=f"keep only these object categories, comma-separated ({', '.join(CATEGORIES)})")]

    # --- planning -------------------------------------------------------------
    def _meta_path(self, split: str, sample_id: str) -> Path:
        return self.root / split / "meta" / f"{sample_id}.pkl"

    def _load_meta(self, path: Path) -> dict:
        return load_pickle_dict(path)

    def _object_of(self, meta: dict, path) -> tuple[str, str]:
        try:
            cls_id, model_id = str(meta["class_id"]), str(meta["sample_id"])
        except KeyError as e:
            raise SampleError(f"{path}: key {e} missing") from None
        if not re.fullmatch(r"\d{8}", cls_id) or not re.fullmatch(r"[0-9a-zA-Z]+", model_id):
            raise SampleError(f"{path}: class_id {cls_id!r} / sample_id {model_id!r} are not ShapeNet ids")
        return cls_id, model_id

    def enumerate(self, preset: Preset) -> Candidates:
        split = preset.name
        meta_dir = self.root / split / "meta"
        if not meta_dir.is_dir():
            raise UsageError(f"--root {self.root}: {split}/meta missing")
        ids = sorted(m.group(1) for m in map(_ID.match, (p.name for p in meta_dir.iterdir())) if m)
        cols = {c: [] for c in ("key", "object_id", "sample_id", "_split", "_class_id")}
        rejects = []
        for sid in ids:
            path = self._meta_path(split, sid)
            try:
                cls_id, model_id = self._object_of(self._load_meta(path), path)
            except SampleError as e:
                rejects.append({"key": f"obman_{split}_{sid}", "sample_id": sid, "reason": str(e)})
                continue
            if self.synsets and cls_id not in self.synsets:
                continue
            cols["key"].append(f"obman_{split}_{sid}")
            cols["object_id"].append(f"{cls_id}_{model_id}")
            cols["sample_id"].append(sid)
            cols["_split"].append(split)
            cols["_class_id"].append(cls_id)
        stages = []
        if self.synsets:
            stages.append({"stage": "categories",
                           "params": {"categories": list(self.options.categories), "synsets": self.synsets},
                           "definition": "meta class_id is one of the synsets", "count": len(cols["key"])})
        return Candidates(cols, private=("_split", "_class_id"), rejects=rejects, stages=stages, total=len(ids))

    def object_paths(self, object_ids) -> dict[str, Path]:
        paths = {}
        for oid in object_ids:
            cls_id, model_id = oid.split("_", 1)
            folder = self.shapenet_root / cls_id / model_id / "models"
            paths[oid] = next((folder / f for f in MODEL_FILES if (folder / f).is_file()), folder / MODEL_FILES[1])
        if paths and not any(p.is_file() for p in paths.values()):
            example = next(iter(sorted(paths.values())))
            raise UsageError(f"--shapenet-root {self.shapenet_root}: matches no sample's model (e.g. {example} "
                             "does not exist)")
        return paths

    # --- reading --------------------------------------------------------------
    def input_files(self, row, extras=()) -> list[Path]:
        return [self._meta_path(row["_split"], row["sample_id"]), self._rgb_path(row["_split"], row["sample_id"])]

    def _rgb_path(self, split: str, sid: str) -> Path:
        return self.root / split / "rgb" / f"{sid}.jpg"

    def read(self, row, extras=()) -> schema.Sample:
        split, sid = row["_split"], row["sample_id"]
        path = self._meta_path(split, sid)
        meta = self._load_meta(path)
        cls_id, model_id = self._object_of(meta, path)
        if f"{cls_id}_{model_id}" != row["object_id"]:
            raise SampleError(f"{path}: object changed since planning ({cls_id}_{model_id} != {row['object_id']})")
        side = str(meta.get("side", "right"))
        if side != "right":
            raise SampleError(f"{path}: side {side!r}; ObMan hands are right hands")
        a = {k: checked_array(meta, k, REQUIRED[k], path) for k in REQUIRED}
        affine = a["affine_transform"]
        if np.abs(affine[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise SampleError(f"{path}: affine_transform last row is not [0 0 0 1]")
        to_cam = geometry.rigid(CAM_EXTR, np.zeros(3))
        arrays = {
            "intrinsics": INTRINSICS,
            "joints3d": a["coords_3d"] @ CAM_EXTR.T,  # already in the standard joint order
            "joints2d": a["coords_2d"],
            "hand_verts": a["verts_3d"] @ CAM_EXTR.T,
            "mano_pose": a["hand_pose"],
            "obj_pose": to_cam @ affine,  # the scale is inside affine_transform: applied once
        }
        if "hand_trans" in meta:
            trans = np.asarray(meta["hand_trans"], dtype=np.float64).reshape(-1)
            if trans.shape == (3,) and np.isfinite(trans).all():
                arrays["mano_trans"] = trans
        extra = {"split": split, "category": CATEGORY_OF.get(cls_id, ""), "shapenet_class_id": cls_id,
                 "shapenet_model_id": model_id,
                 "obj_path": f"{cls_id}/{model_id}/models/model_normalized.obj",
                 "affine_transform": [float(x) for x in affine.reshape(-1)]}
        for k in GRASP_SCALARS:
            v = meta.get(k)
            extra[k] = float(v) if isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v) else None
        if "pca_pose" in meta:
            pca = np.asarray(meta["pca_pose"], dtype=np.float64).reshape(-1)
            if pca.shape == (45,) and np.isfinite(pca).all():
                extra["pca_pose"] = [float(x) for x in pca]
        img_path = self._rgb_path(split, sid)
        image = read_image(img_path)
        extra_bytes = {}
        if "depth" in extras:
            extra_bytes["depth"] = self._depth_png(split, sid, meta, path)
        if "seg" in extras:
            extra_bytes["seg"] = self._seg_png(split, sid)
        return self.make_sample(row, img_path, IMAGE_SIZE, "expected 256x256", image=image, side="right",
                                object_id=row["object_id"], arrays=arrays, mano_convention="obman_grasp_aa48",
                                extras=extra_bytes, extra_meta=extra)

    def _read_3ch(self, path: Path) -> np.ndarray:
        img = images.decode(read_image(path, "file"))
        if img.shape != (IMAGE_SIZE[1], IMAGE_SIZE[0], 3) or img.dtype != np.uint8:
            raise SampleError(f"{path}: expected a 256x256 3-channel 8-bit PNG, got {img.dtype}{img.shape}")
        return img

    def _depth_png(self, split, sid, meta, meta_path) -> bytes:
        """Full-render depth (OpenCV channel 0) decoded to metres, stored as uint16 millimetres."""
        img = self._read_3ch(self.root / split / "depth" / f"{sid}.png")
        try:
            far, near = float(meta["depth_min"]), float(meta["depth_max"])
        except (KeyError, TypeError, ValueError):
            raise SampleError(f"{meta_path}: depth_min/depth_max missing (needed for --with depth)") from None
        d = decode_depth(img[..., 0], far, near)
        mm = np.where(np.isfinite(d), np.round(d * 1000.0), 0).clip(0, 65535).astype(np.uint16)
        return images.encode_png(mm)

    def _seg_png(self, split, sid) -> bytes:
        """Labels from the full render (channel 0): 0 background, 1 object, 255 right hand."""
        img = self._read_3ch(self.root / split / "segm" / f"{sid}.png")
        full = img[..., 0]
        seg = np.zeros(full.shape, np.uint8)
        seg[full == SEGM_OBJECT] = 1
        seg[np.isin(full, SEGM_HAND)] = 255
        return images.encode_png(seg)

    def manifest_extra(self, preset: Preset) -> dict:
        return {"obman": {"intrinsics": "fx = fy = 480, cx = cy = 128 (256x256)",
                          "native_frame": "Blender camera, converted with cam_extr = diag(1, -1, -1)",
                          "object_pose": "diag(cam_extr, 1) @ affine_transform (scale inside; obj_scale not re-applied)",
                          "shapenet_root": str(self.shapenet_root),
                          "mano": "hand_pose as given (GraspIt grasp frame, not the camera): mano_to_cam unknown (NaN);"
                                  " supervise with joints3d / hand_verts",
                          "depth_units": "uint16 millimetres decoded from the full render (0 = no hit)",
                          "seg_labels": "0 background, 1 object, 255 right hand (from segm channel 0)"}}
