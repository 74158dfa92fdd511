"""HO-3D v2 (Hampali et al., CVPR 2020) in the layout of the official release.

Samples follow ``train.txt`` / ``evaluation.txt`` line by line (the evaluation order is the
challenge's submission order). Meta pickles are opened only through ``hodata.safe_pickle``.
Everything 3D is converted from the OpenGL camera frame to OpenCV once, here, with
``C = diag(1, -1, -1)``; joints are reordered from the HO-3D (MANO + tips) order to the
standard order. MANO parameters are stored as given, with ``mano_to_cam = diag(C, 1)``: MANO
output (metres, ``handTrans`` added) is in the OpenGL camera, so C takes it into the sample's
frame without needing the MANO files.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hodata import conventions, geometry, safe_pickle, schema
from hodata.errors import SampleError, UsageError
from hodata.sources.base import Candidates, CliOption, Preset, Source, SourceOptions
from hodata.sources.reading import checked_array, load_pickle_dict, read_image

IMAGE_SIZE = (640, 480)
LIST_FILES = {"train": "train.txt", "evaluation": "evaluation.txt"}

# Sequence -> grasped object. Used to know the objects before any pickle is
# read; every sample's own objName is checked against it.
_TRAIN_GROUPS = {
    "021_bleach_cleanser": ("ABF10", "ABF11", "ABF12", "ABF13", "ABF14", "SB10", "SB12", "SB14"),
    "011_banana": ("BB10", "BB11", "BB12", "BB13", "BB14", "SiBF10", "SiBF11", "SiBF12", "SiBF13", "SiBF14"),
    "010_potted_meat_can": ("GPMF10", "GPMF11", "GPMF12", "GPMF13", "GPMF14"),
    "037_scissors": ("GSF10", "GSF11", "GSF12", "GSF13", "GSF14"),
    "003_cracker_box": ("MC1", "MC2", "MC4", "MC5", "MC6"),
    "035_power_drill": ("MDF10", "MDF11", "MDF12", "MDF13", "MDF14", "ND2"),
    "006_mustard_bottle": ("SM2", "SM3", "SM4", "SM5"),
    "025_mug": ("SMu1", "SMu40", "SMu41", "SMu42"),
    "004_sugar_box": ("SS1", "SS2", "SS3", "ShSu10", "ShSu12", "ShSu13", "ShSu14", "SiS1"),
}
_EVALUATION_GROUPS = {
    "006_mustard_bottle": ("SM1",),
    "021_bleach_cleanser": ("SB11", "SB13"),
    "019_pitcher_base": ("AP10", "AP11", "AP12", "AP13", "AP14"),
    "010_potted_meat_can": ("MPM10", "MPM11", "MPM12", "MPM13", "MPM14"),
}
TRAIN_SEQUENCES = {s: o for o, seqs in _TRAIN_GROUPS.items() for s in seqs}
EVALUATION_SEQUENCES = {s: o for o, seqs in _EVALUATION_GROUPS.items() for s in seqs}
OBJECTS = tuple(sorted(set(TRAIN_SEQUENCES.values()) | set(EVALUATION_SEQUENCES.values())))

_MULTIVIEW = re.compile(r"^([A-Za-z]+\d)(\d)$")


def capture_of(sequence: str) -> str:
    """The capture a sequence is one camera view of: a two-digit suffix is capture digit +
    camera digit (ABF10..ABF14 -> ABF1, SMu40..SMu42 -> SMu4); other names are single-view
    captures of their own (MC1, SM2, ND2, ...)."""
    m = _MULTIVIEW.match(sequence)
    return m.group(1) if m else sequence


# Capture-level hold-out of train.txt (hodata's definition: HO-3D publishes no validation split that is
# capture-safe). One capture per object that has several, so validation objects are all seen in
# training: 8 of the 55 train sequences.
VALIDATION_CAPTURES = ("SB1", "MC6", "ND2", "SM5", "SMu1", "SS3")

PRESETS = {
    "train": Preset("train", "official train split: every line of train.txt, in order", official_size=66034,
                    params={"list": "train"}),
    "evaluation": Preset("evaluation", "official evaluation split: every line of evaluation.txt, in submission "
                                       "order (hand: root joint and box only)", official_size=11524,
                         params={"list": "evaluation"}),
    "capture-train": Preset("capture-train", "train.txt without the validation captures "
                                             f"({', '.join(VALIDATION_CAPTURES)}; all views of a capture together)",
                            params={"list": "train", "exclude_captures": VALIDATION_CAPTURES}),
    "capture-val": Preset("capture-val", "the validation captures of train.txt "
                                         f"({', '.join(VALIDATION_CAPTURES)}), in train.txt order",
                          params={"list": "train", "only_captures": VALIDATION_CAPTURES}),
}


@dataclass(frozen=True)
class Release:
    """What differs between the HO-3D releases (everything else — layout, meta keys, frames,
    joint order — is shared)."""

    version: str
    image_ext: str           # rgb/<id>.<ext>
    official_sizes: dict     # list -> frames in the toolkit's db_size
    mano_convention: str
    key_prefix: str          # distinct per release, so keys of v2 and v3 never collide
    fingertips: str          # conventions.MANO_TIP_IDS entry for MANO-derived joints


RELEASES = {
    "v2": Release("v2", "png", {"train": 66034, "evaluation": 11524}, "ho3d_aa48", "ho3d", "ho3d_v2"),
    # v3: refined annotations, JPEG frames; calibration/ and manual_annotations/ are not read.
    "v3": Release("v3", "jpg", {"train": 78297, "evaluation": 20137}, "ho3d_v3_aa48", "ho3dv3", "ho3d_v3"),
}
PRESETS_BY_RELEASE = {
    version: {name: dataclasses.replace(
        p, description=f"HO-3D {version}: {p.description}",
        official_size=rel.official_sizes[p.params["list"]] if p.official_size else None)
        for name, p in PRESETS.items()}
    for version, rel in RELEASES.items()}

# Keys each kind of meta pickle must have; others are ignored.
TRAIN_KEYS = ("handPose", "handBeta", "handTrans", "handJoints3D", "camMat", "objRot", "objTrans",
              "objCorners3D", "objCorners3DRest", "objName")
EVALUATION_KEYS = ("handJoints3D", "handBoundingBox", "camMat", "objRot", "objTrans", "objCorners3D",
                   "objCorners3DRest", "objName")

C = conventions.OPENGL_TO_OPENCV
MANO_TO_CAM = geometry.rigid(C, np.zeros(3))
_LINE = re.compile(r"^([A-Za-z0-9]+)/(\d{4})$")


@dataclass(frozen=True)
class HO3DOptions(SourceOptions):
    ycb_models: str | None = None  # default: ROOT/models
    version: str = "v2"

    def check(self) -> None:
        if self.version not in RELEASES:
            raise UsageError(f"--version {self.version}: expected {' or '.join(RELEASES)}")


class HO3D(Source):
    name = "ho3d"
    description = ("HO-3D v2 (68 sequences, PNG) and v3 (--version v3: refined poses, JPEG): one right hand with "
                   "YCB objects, 640x480, MANO and object poses")
    licence = ("HO-3D terms of use: academic, non-commercial research only; redistributing the dataset or shards "
               "derived from it, in whole or in part, is not allowed without permission. Cite HOnnotate (CVPR 2020).")
    # frame: the 4-digit file id as a number (the key keeps the zero-padded name)
    id_columns = {"sequence": "string", "frame": "int64"}
    PRESETS = PRESETS
    Options = HO3DOptions
    mano_capable = True

    @staticmethod
    def is_root(path: Path) -> bool:
        return any((path / d).is_dir() for d in LIST_FILES) and any((path / f).is_file() for f in LIST_FILES.values())

    def __init__(self, root, options=None):
        super().__init__(root, options)
        if not self.is_root(self.root):
            raise self.not_a_tree("not an HO-3D tree (needs train/ or evaluation/ and train.txt or evaluation.txt)")
        models = self.options.ycb_models
        self.models_dir = Path(models) if models else self.root / "models"
        self.options = dataclasses.replace(self.options, ycb_models=str(self.models_dir))
        self.release = RELEASES[self.options.version]
        self._first_object: dict[str, str] = {}

    @classmethod
    def preset_tables(cls):
        return PRESETS_BY_RELEASE

    def presets(self):
        return PRESETS_BY_RELEASE[self.release.version]

    @property
    def dataset_version(self) -> str:
        return self.release.version

    def default_name(self, preset: Preset) -> str:
        # v2 outputs keep their historical name (ho3d-train); v3 outputs say so (ho3d-v3-train)
        return f"ho3d-{preset.name}" if self.release.version == "v2" else super().default_name(preset)

    @property
    def optional_arrays(self) -> tuple[str, ...]:
        return ("hand_vert_contact",) if self.release.version == "v3" else ()

    @classmethod
    def cli_options(cls) -> list[CliOption]:
        return [CliOption("--ycb-models", type=Path, default=None,
                          help="YCB models folder with <objName>/textured_simple.obj (default: ROOT/models)"),
                CliOption("--version", choices=tuple(RELEASES), default="v2",
                          help="ho3d: the release the tree is (v2: PNG frames; v3: JPEG frames, refined poses)")]

    # --- planning -------------------------------------------------------------
    def list_lines(self, folder: str) -> list[tuple[str, str]]:
        path = self.root / LIST_FILES[folder]
        if not path.is_file():
            raise UsageError(f"--root {self.root}: {path.name} missing (needed for the {folder} presets)")
        if not (self.root / folder).is_dir():
            raise UsageError(f"--root {self.root}: {folder}/ folder missing")
        out = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            line = line.strip()
            if not line:
                continue
            m = _LINE.match(line)
            if not m:
                raise UsageError(f"{path}:{n}: {line[:60]!r} is not SEQ/NNNN")
            out.append((m.group(1), m.group(2)))
        return out

    def _object_of(self, folder: str, sequence: str) -> str:
        """The sequence's object: from the release table, else from its first meta pickle."""
        known = (TRAIN_SEQUENCES if folder == "train" else EVALUATION_SEQUENCES).get(sequence)
        if known:
            return known
        if sequence not in self._first_object:
            name = ""
            metas = sorted((self.root / folder / sequence / "meta").glob("*.pkl"))
            for p in metas[:3]:
                try:
                    name = str(safe_pickle.load(p).get("objName", ""))
                    break
                except Exception:  # noqa: BLE001 - the sample itself is rejected later
                    continue
            self._first_object[sequence] = name
        return self._first_object[sequence]

    def enumerate(self, preset: Preset) -> Candidates:
        p = preset.params
        folder = p["list"]
        lines = self.list_lines(folder)
        only, exclude = p.get("only_captures"), p.get("exclude_captures")
        cols = {c: [] for c in ("key", "object_id", "sequence", "frame", "_folder")}
        for seq, frame in lines:
            cap = capture_of(seq)
            if (only is not None and cap not in only) or (exclude is not None and cap in exclude):
                continue
            cols["key"].append(f"{self.release.key_prefix}_{folder}_{seq}_{frame}")
            cols["object_id"].append(self._object_of(folder, seq))
            cols["sequence"].append(seq)
            cols["frame"].append(int(frame))
            cols["_folder"].append(folder)
        return Candidates(cols, private=("_folder",))

    def object_paths(self, object_ids) -> dict[str, Path]:
        return {o: self.models_dir / o / "textured_simple.obj" for o in object_ids}

    # --- reading --------------------------------------------------------------
    def _meta_path(self, row) -> Path:
        return self.root / row["_folder"] / row["sequence"] / "meta" / f"{row['frame']:04d}.pkl"

    def _image_path(self, row) -> Path:
        return self.root / row["_folder"] / row["sequence"] / "rgb" / f"{row['frame']:04d}.{self.release.image_ext}"

    def input_files(self, row, extras=()) -> list[Path]:
        return [self._meta_path(row), self._image_path(row)]

    def load_meta(self, row) -> tuple[dict, Path]:
        path = self._meta_path(row)
        return load_pickle_dict(path), path

    def read(self, row, extras=()) -> schema.Sample:
        folder = row["_folder"]
        meta, path = self.load_meta(row)
        evaluation = folder == "evaluation"
        keys = EVALUATION_KEYS if evaluation else TRAIN_KEYS
        missing = [k for k in keys if k not in meta or meta[k] is None]
        if missing:
            raise SampleError(f"{path}: keys missing or None: {', '.join(missing)}")
        obj_name = str(meta["objName"])
        if obj_name != row["object_id"]:
            raise SampleError(f"{path}: objName {obj_name!r} but the sequence's object is {row['object_id']!r}")
        K = checked_array(meta, "camMat", [(3, 3)], path)
        rot = checked_array(meta, "objRot", [(3,), (3, 1), (1, 3)], path).reshape(3)
        trans = checked_array(meta, "objTrans", [(3,), (3, 1), (1, 3)], path).reshape(3)
        corners = checked_array(meta, "objCorners3D", [(8, 3)], path)
        arrays = {
            "intrinsics": K,
            # X_cv = C X_gl: R_cv = C R, t_cv = C t against the native YCB model.
            "obj_pose": geometry.rigid(C @ geometry.axis_angle_to_matrix(rot), C @ trans),
            "obj_corners3d": corners @ C.T,
        }
        extra = {"split": folder}
        if evaluation:
            root = checked_array(meta, "handJoints3D", [(3,), (1, 3)], path).reshape(3)
            j3 = np.full((21, 3), np.nan)
            j3[conventions.ROOT_JOINT] = C @ root
            arrays["joints3d"] = j3
            arrays["hand_bbox"] = checked_array(meta, "handBoundingBox", [(4,)], path)
        else:
            j3_gl = checked_array(meta, "handJoints3D", [(21, 3)], path)
            j3 = conventions.reorder(j3_gl @ C.T, conventions.HO3D_TO_STANDARD)
            if (j3[:, 2] <= 0).any():
                raise SampleError(f"{path}: hand joints behind the camera after OpenGL->OpenCV "
                                  "(expected negative z in the pickle)")
            arrays.update(joints3d=j3, joints2d=geometry.project(j3, K),
                          mano_pose=checked_array(meta, "handPose", [(48,)], path),
                          mano_betas=checked_array(meta, "handBeta", [(10,)], path),
                          mano_trans=checked_array(meta, "handTrans", [(3,)], path),
                          mano_to_cam=MANO_TO_CAM)
            verts = self.mano_vertices(arrays, self.release.mano_convention, "right")
            if verts is not None:
                arrays["hand_verts"] = verts
            if "hand_vert_contact" in self.optional_arrays and meta.get("handVertContact") is not None:
                arrays["hand_vert_contact"] = checked_array(meta, "handVertContact", [(778,), (778, 1)],
                                                            path).reshape(778)
        img_path = self._image_path(row)
        image = read_image(img_path)
        return self.make_sample(row, img_path, IMAGE_SIZE,
                                f"expected {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]} (HO-3D {self.release.version})",
                                image=image, side="right", object_id=obj_name, arrays=arrays,
                                mano_convention="none" if evaluation else self.release.mano_convention,
                                extra_meta=extra)

    def manifest_extra(self, preset: Preset) -> dict:
        p = preset.params
        folder = p["list"]
        tips = conventions.MANO_TIP_IDS[self.release.fingertips]
        tip_source = "annotation code" if self.release.version == "v2" else "toolkit of the v3 era"
        return {"ho3d": {"version": self.release.version, "list_file": LIST_FILES[folder],
                         "validation_captures": list(VALIDATION_CAPTURES) if preset.name.startswith("capture-") else None,
                         "native_frame": "OpenGL camera, converted with C = diag(1, -1, -1)",
                         "native_joint_order": "HO-3D (MANO 16 + tips), reordered with "
                                               f"{list(conventions.HO3D_TO_STANDARD)}",
                         "fingertips": f"HO-3D {self.release.version} {tip_source} ids "
                                       f"{'/'.join(map(str, tips))} (for MANO-derived joints)",
                         # The release's list file against what the folder holds: frames with an
                         # image but no line are not part of the split (the v3 README's total
                         # of annotated images is larger than its two lists).
                         "frames_listed": len(self.list_lines(folder)),
                         "frames_on_disk": self._frames_on_disk(folder),
                         "models": str(self.models_dir)}}

    def _frames_on_disk(self, folder: str) -> int:
        n = 0
        for seq in sorted((self.root / folder).iterdir()):
            rgb = seq / "rgb"
            if rgb.is_dir():
                n += sum(1 for e in rgb.iterdir() if e.name.endswith(f".{self.release.image_ext}"))
        return n
