"""DexYCB (Chao et al., CVPR 2021) in the layout of the official release.

Splits follow the dex-ycb-toolkit exactly: subjects in index order,
their sequences in sorted-name order, then camera-major over the selected serials, frames
0 .. num_frames-1. DexYCB⁻ (``minus-*``) is S0 restricted to annotated frames whose grasped
object lies within ``--contact-mm`` of the hand.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hodata import geometry, schema
from hodata.errors import SampleError, UsageError
from hodata.npio import read_npz
from hodata.sources.base import (CONTACT_MM_OPTION, DEFAULT_CONTACT_MM, Candidates, CliOption, FilterOutcome,
                                 FilterStage, Preset, Source, SourceOptions)
from hodata.sources.reading import read_image, read_yaml

# Real sequences have 66-76 frames; a meta.yml claiming millions would make the plan exhaust memory.
MAX_FRAMES_PER_SEQUENCE = 10_000

# Subject folders by index; old downloads use person names with the same date prefix.
SUBJECTS = (
    "20200709-subject-01", "20200813-subject-02", "20200820-subject-03", "20200903-subject-04",
    "20200908-subject-05", "20200918-subject-06", "20200928-subject-07", "20201002-subject-08",
    "20201015-subject-09", "20201022-subject-10",
)
SERIALS = (
    "836212060125", "839512060362", "840412060917", "841412060263",
    "932122060857", "932122060861", "932122061900", "932122062010",
)
YCB_CLASSES = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}
SEQUENCES_PER_SUBJECT = 100
_EYE3 = np.eye(3)
IMAGE_SIZE = (640, 480)

_ALL_SUBJECTS = tuple(range(10))
_ALL_SERIALS = tuple(range(8))
_ALL_SEQ = tuple(range(SEQUENCES_PER_SUBJECT))
_S3_VAL_BLOCKS = (3, 19)
_S3_TEST_BLOCKS = (7, 11, 15)

# The toolkit's selection table: subject, serial and sequence indices.
SPLITS = {
    "s0-train": (_ALL_SUBJECTS, _ALL_SERIALS, tuple(i for i in _ALL_SEQ if i % 5 != 4)),
    "s0-val": ((0, 1), _ALL_SERIALS, tuple(i for i in _ALL_SEQ if i % 5 == 4)),
    "s0-test": (tuple(range(2, 10)), _ALL_SERIALS, tuple(i for i in _ALL_SEQ if i % 5 == 4)),
    "s1-train": ((0, 1, 2, 3, 4, 5, 9), _ALL_SERIALS, _ALL_SEQ),
    "s1-val": ((6,), _ALL_SERIALS, _ALL_SEQ),
    "s1-test": ((7, 8), _ALL_SERIALS, _ALL_SEQ),
    "s2-train": (_ALL_SUBJECTS, tuple(range(6)), _ALL_SEQ),
    "s2-val": (_ALL_SUBJECTS, (6,), _ALL_SEQ),
    "s2-test": (_ALL_SUBJECTS, (7,), _ALL_SEQ),
    "s3-train": (_ALL_SUBJECTS, _ALL_SERIALS, tuple(i for i in _ALL_SEQ if i // 5 not in _S3_VAL_BLOCKS + _S3_TEST_BLOCKS)),
    "s3-val": (_ALL_SUBJECTS, _ALL_SERIALS, tuple(i for i in _ALL_SEQ if i // 5 in _S3_VAL_BLOCKS)),
    "s3-test": (_ALL_SUBJECTS, _ALL_SERIALS, tuple(i for i in _ALL_SEQ if i // 5 in _S3_TEST_BLOCKS)),
}
OFFICIAL_SIZES = {
    "s0-train": 465504, "s0-val": 23200, "s0-test": 93264,
    "s1-train": 407088, "s1-val": 58592, "s1-test": 116288,
    "s2-train": 436476, "s2-val": 72746, "s2-test": 72746,
    "s3-train": 436416, "s3-val": 58192, "s3-test": 87360,
}
MINUS_FILTERS = (
    FilterStage("annotated", "pose_m not all zero, joint_3d not all -1, grasped-object pose_y not all zero"),
    FilterStage("contact", "min distance between the hand points and the posed grasped-object vertices (camera "
                           "frame) <= contact_mm",
                option_params=(("contact_mm", "contact_mm"), ("points", "contact_points"))),
)

_SETUP_DESCRIPTION = {"s0": "default", "s1": "unseen subjects", "s2": "unseen views", "s3": "unseen grasped objects"}
PRESETS = {
    name: Preset(name, f"official {name[:2].upper()} ({_SETUP_DESCRIPTION[name[:2]]}) {name[3:]} split",
                 official_size=OFFICIAL_SIZES[name])
    for name in SPLITS
}
for _split in ("train", "val", "test"):
    PRESETS[f"minus-{_split}"] = Preset(
        f"minus-{_split}",
        f"DexYCB⁻: s0-{_split} frames with hand and grasped-object pose, hand within the contact threshold of the object",
        filters=MINUS_FILTERS, params={"base": f"s0-{_split}"})

_SUBJECT_RE = re.compile(r"^(\d{8})-")
_SEQUENCE_RE = re.compile(r"^\d{8}_\d{6}$")


@dataclass(frozen=True)
class DexYCBOptions(SourceOptions):
    contact_mm: float = DEFAULT_CONTACT_MM
    contact_points: str = "joints"

    def check(self) -> None:
        object.__setattr__(self, "contact_mm", float(self.contact_mm))
        if self.contact_points not in ("joints", "verts"):
            raise UsageError(f"--contact-points {self.contact_points}: expected joints or verts")
        if not self.contact_mm > 0:
            raise UsageError(f"--contact-mm {self.contact_mm}: must be > 0")


class DexYCB(Source):
    name = "dexycb"
    description = "DexYCB: 10 subjects x 1000 grasp sequences x 8 cameras, 640x480, MANO and YCB object poses"
    licence = ("DexYCB terms of use apply (see the DexYCB site); converted shards are for local research use "
               "and must not be redistributed until the terms are checked.")
    id_columns = {"subject": "string", "sequence": "string", "serial": "string", "frame": "int64"}
    PRESETS = PRESETS
    Options = DexYCBOptions
    extras_supported = ("depth", "seg")
    mano_capable = True

    @staticmethod
    def is_root(path: Path) -> bool:
        return (path / "calibration").is_dir()

    def __init__(self, root, options=None):
        super().__init__(root, options)
        if not self.is_root(self.root):
            raise self.not_a_tree("not a DexYCB tree (no calibration/ folder)")
        by_date = {s[:8]: i for i, s in enumerate(SUBJECTS)}
        self.subject_dirs: dict[int, str] = {}
        for d in sorted(p.name for p in self.root.iterdir() if p.is_dir()):
            m = _SUBJECT_RE.match(d)
            if m and m.group(1) in by_date:
                self.subject_dirs[by_date[m.group(1)]] = d
        if not self.subject_dirs:
            raise self.not_a_tree("not a DexYCB tree (no 2020MMDD-subject-NN folders)")
        missing = [SUBJECTS[i] for i in range(10) if i not in self.subject_dirs]
        if missing:
            self.warnings.append(f"tree lacks {len(missing)} of 10 subjects: {', '.join(missing)}")
        if self.options.contact_points == "verts" and self._mano is None:
            from hodata.mano import DOWNLOAD_HINT

            raise UsageError(f"--contact-points verts needs the MANO files: {DOWNLOAD_HINT}")
        self._sequences: dict[int, list[str]] = {}
        self._meta: dict[tuple[str, str], dict] = {}
        self._K: dict[str, np.ndarray] = {}
        self._betas: dict[str, np.ndarray] = {}

    # --- command line ---------------------------------------------------------
    @classmethod
    def cli_options(cls) -> list[CliOption]:
        return [CONTACT_MM_OPTION,
                CliOption("--contact-points", choices=("joints", "verts"), default="joints",
                          help="hand points for the DexYCB⁻ distance: the 21 joints, or the 778 MANO vertices")]

    # --- tree -----------------------------------------------------------------
    def sequences(self, subject_idx: int) -> list[str]:
        if subject_idx not in self._sequences:
            sdir = self.root / self.subject_dirs[subject_idx]
            seqs = sorted(p.name for p in sdir.iterdir() if p.is_dir() and _SEQUENCE_RE.match(p.name))
            if len(seqs) != SEQUENCES_PER_SUBJECT:
                raise UsageError(f"{sdir}: expected {SEQUENCES_PER_SUBJECT} sequence folders, found {len(seqs)} "
                                 "(the official splits are defined on the complete tree)")
            self._sequences[subject_idx] = seqs
        return self._sequences[subject_idx]

    def meta(self, subject: str, sequence: str) -> dict:
        k = (subject, sequence)
        if k not in self._meta:
            path = self.root / subject / sequence / "meta.yml"
            m = read_yaml(path)
            try:
                serials = [str(s) for s in m["serials"]]
                num_frames = int(m["num_frames"])
                ycb_ids = [int(i) for i in m["ycb_ids"]]
                grasp_ind = int(m["ycb_grasp_ind"])
                side = str(m["mano_sides"][0])
                calib = str(m["mano_calib"][0])
            except (KeyError, TypeError, ValueError, IndexError) as e:
                raise SampleError(f"{path}: missing or malformed key ({type(e).__name__}: {e})") from None
            if not 0 <= grasp_ind < len(ycb_ids) or ycb_ids[grasp_ind] not in YCB_CLASSES:
                raise SampleError(f"{path}: ycb_grasp_ind {grasp_ind} does not index a YCB id in {ycb_ids}")
            if side not in ("right", "left") or not 0 <= num_frames <= MAX_FRAMES_PER_SEQUENCE:
                raise SampleError(f"{path}: bad mano_sides {side!r} or num_frames {num_frames} (expected "
                                  f"0..{MAX_FRAMES_PER_SEQUENCE}; the release has 66-76)")
            self._meta[k] = {"serials": serials, "num_frames": num_frames, "ycb_ids": ycb_ids,
                             "grasp_ind": grasp_ind, "side": side, "mano_calib": calib,
                             "object_id": YCB_CLASSES[ycb_ids[grasp_ind]]}
        return self._meta[k]

    def intrinsics(self, serial: str) -> np.ndarray:
        if serial not in self._K:
            path = self.root / "calibration" / "intrinsics" / f"{serial}_{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}.yml"
            c = read_yaml(path)
            try:
                col = c["color"]
                K = np.array([[col["fx"], 0, col["ppx"]], [0, col["fy"], col["ppy"]], [0, 0, 1]], dtype=np.float64)
            except (KeyError, TypeError, ValueError) as e:
                raise SampleError(f"{path}: no colour intrinsics ({e})") from None
            self._K[serial] = K
        return self._K[serial]

    def betas(self, calib: str) -> np.ndarray:
        if calib not in self._betas:
            path = self.root / "calibration" / f"mano_{calib}" / "mano.yml"
            b = np.asarray(read_yaml(path).get("betas"), dtype=np.float64)
            if b.shape != (10,) or not np.isfinite(b).all():
                raise SampleError(f"{path}: betas must be 10 finite numbers")
            self._betas[calib] = b
        return self._betas[calib]

    # --- planning -------------------------------------------------------------
    def enumerate(self, preset: Preset) -> Candidates:
        subj_sel, serial_sel, seq_sel = SPLITS[preset.params.get("base", preset.name)]
        cols = {c: [] for c in ("key", "object_id", "subject", "sequence", "serial", "frame", "side")}
        rejects = []
        for si in subj_sel:
            if si not in self.subject_dirs:
                continue
            subject = self.subject_dirs[si]
            seqs = self.sequences(si)
            for qi in seq_sel:
                sequence = seqs[qi]
                try:
                    m = self.meta(subject, sequence)
                except SampleError as e:
                    rejects.append({"key": None, "subject": subject, "sequence": sequence,
                                              "reason": f"whole sequence skipped: {e}"})
                    continue
                for ci in serial_sel:
                    serial = SERIALS[ci]
                    prefix = f"dexycb_{subject}_{sequence}_{serial}_"
                    n = m["num_frames"]
                    cols["key"].extend(f"{prefix}{f:06d}" for f in range(n))
                    cols["object_id"].extend([m["object_id"]] * n)
                    cols["subject"].extend([subject] * n)
                    cols["sequence"].extend([sequence] * n)
                    cols["serial"].extend([serial] * n)
                    cols["frame"].extend(range(n))
                    cols["side"].extend([m["side"]] * n)
        return Candidates(cols, private=("side",), rejects=rejects)

    def filter_rows(self, preset, rows, objects) -> list[FilterOutcome]:
        out = []
        thr = self.options.contact_mm / 1000.0
        for row in rows:
            try:
                lab = self._labels(row)
            except SampleError as e:
                out.append(FilterOutcome(0, str(e)))
                continue
            j3, pose = lab["joints3d"], lab["obj_pose"]
            if not (lab["has_hand"] and pose is not None):
                out.append(FilterOutcome(0))
                continue
            if row["object_id"] not in objects:
                out.append(FilterOutcome(1, f"object model unavailable: {objects.info.get('failed', {}).get(row['object_id'], row['object_id'])}"))
                continue
            points = j3
            if self.options.contact_points == "verts":
                points = self.mano_vertices(self._mano_arrays(row, lab), "dexycb_pca45", row["side"])
            d = objects.min_distance(row["object_id"], pose, points)
            out.append(FilterOutcome(2 if d <= thr else 1))
        return out

    def object_paths(self, object_ids) -> dict[str, Path]:
        return {o: self.root / "models" / o / "textured_simple.obj" for o in object_ids}

    # --- reading --------------------------------------------------------------
    def _frame_file(self, row, stem: str, ext: str) -> Path:
        # one string join (pathlib's per-part joins cost more than the rest of the lookup)
        return Path(f"{self.root}/{row['subject']}/{row['sequence']}/{row['serial']}/{stem}_{row['frame']:06d}.{ext}")

    def input_files(self, row, extras=()) -> list[Path]:
        files = [self._frame_file(row, "labels", "npz"), self._frame_file(row, "color", "jpg")]
        if "depth" in extras:
            files.append(self._frame_file(row, "aligned_depth_to_color", "png"))
        return files

    def _labels(self, row, with_seg: bool = False) -> dict:
        """Parsed and checked labels of one frame, in the schema's units (``seg`` only on request:
        decompressing it costs more than everything else in the file)."""
        m = self.meta(row["subject"], row["sequence"])
        path = self._frame_file(row, "labels", "npz")
        try:
            lab = read_npz(path, ("pose_y", "pose_m", "joint_3d", "joint_2d") + (("seg",) if with_seg else ()))
            seg = lab.pop("seg", None)
        except FileNotFoundError:
            raise SampleError(f"missing {path}") from None
        except KeyError as e:
            raise SampleError(f"{path}: key {e} missing") from None
        except Exception as e:  # noqa: BLE001 - zip/npy errors of a corrupt file
            raise SampleError(f"{path}: corrupt label file ({type(e).__name__}: {e})") from None
        n_obj = len(m["ycb_ids"])
        expected = {"pose_y": (n_obj, 3, 4), "pose_m": (1, 51), "joint_3d": (1, 21, 3), "joint_2d": (1, 21, 2)}
        for k, shape in expected.items():
            if lab[k].shape != shape:
                raise SampleError(f"{path}: {k} has shape {lab[k].shape}, expected {shape}")
            if not np.isfinite(lab[k]).all():
                raise SampleError(f"{path}: {k} contains NaN/inf")
        pose_m = lab["pose_m"][0].astype(np.float64)
        j3 = lab["joint_3d"][0].astype(np.float64)
        j2 = lab["joint_2d"][0].astype(np.float64)
        has_hand = bool(np.any(pose_m != 0)) and not bool(np.all(j3 == -1))
        has_2d = not bool(np.all(j2 == -1))
        py = lab["pose_y"][m["grasp_ind"]].astype(np.float64)
        pose = None
        if np.any(py != 0):
            R = py[:, :3]
            # DexYCB poses are rigid (ObMan's rotation x scale is that dataset's own convention).
            # np.allclose(R @ R.T, I, atol=1e-4), without its overhead
            if not ((np.abs(R @ R.T - _EYE3) <= 1e-4 + 1e-5 * _EYE3).all() and np.linalg.det(R) > 0):
                raise SampleError(f"{path}: pose_y of the grasped object is not a rotation (scaled or sheared)")
            pose = geometry.rigid(R, py[:, 3])
        return {"pose_m": pose_m, "joints3d": j3, "joints2d": j2, "has_hand": has_hand, "has_2d": has_2d,
                "obj_pose": pose, "seg": seg, "path": path}

    def _mano_arrays(self, row, lab) -> dict:
        pose_m = lab["pose_m"]
        m = self.meta(row["subject"], row["sequence"])
        return {"mano_pose": pose_m[:48], "mano_trans": pose_m[48:51], "mano_betas": self.betas(m["mano_calib"]),
                "mano_to_cam": np.eye(4)}

    def read(self, row, extras=()) -> schema.Sample:
        m = self.meta(row["subject"], row["sequence"])
        lab = self._labels(row, with_seg="seg" in extras)
        img_path = self._frame_file(row, "color", "jpg")
        image = read_image(img_path)
        arrays = {"intrinsics": self.intrinsics(row["serial"])}
        if lab["has_hand"]:
            arrays.update(joints3d=lab["joints3d"], **self._mano_arrays(row, lab))
            verts = self.mano_vertices(arrays, "dexycb_pca45", m["side"])
            if verts is not None:
                arrays["hand_verts"] = verts
        if lab["has_2d"]:
            arrays["joints2d"] = lab["joints2d"]
        if lab["obj_pose"] is not None:
            arrays["obj_pose"] = lab["obj_pose"]
        extra_bytes = {}
        if "depth" in extras:
            dpath = self._frame_file(row, "aligned_depth_to_color", "png")
            extra_bytes["depth"] = read_image(dpath, "depth")
        if "seg" in extras:
            if lab["seg"] is None or lab["seg"].shape != (IMAGE_SIZE[1], IMAGE_SIZE[0]):
                raise SampleError(f"{lab['path']}: seg missing or not {IMAGE_SIZE[1]}x{IMAGE_SIZE[0]}")
            from hodata.images import encode_png

            extra_bytes["seg"] = encode_png(lab["seg"].astype(np.uint8))
        sample = self.make_sample(
            row, img_path, IMAGE_SIZE, f"intrinsics are for {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}",
            image=image, side=m["side"], object_id=m["object_id"],
            arrays=arrays, mano_convention="dexycb_pca45" if lab["has_hand"] else "none",
            extras=extra_bytes, extra_meta={"ycb_ids": m["ycb_ids"], "ycb_grasp_ind": m["grasp_ind"]})
        if "depth" in extras:
            from hodata.images import probe

            try:
                probe(extra_bytes["depth"])
            except SampleError as e:
                raise SampleError(f"depth of {img_path}: {e}") from None
        return sample

    def manifest_extra(self, preset: Preset) -> dict:
        return {"mano_betas": "per subject from calibration/mano_<mano_calib>/mano.yml",
                "depth_units": "uint16 millimetres (aligned to colour)",
                # the toolkit's camera indices (S2 holds out cameras 6 and 7), for reports
                "id_labels": {"serial": {serial: f"camera {i} ({serial})" for i, serial in enumerate(SERIALS)}}}
