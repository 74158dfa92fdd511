"""FHB / FPHA (Garcia-Hernando et al., CVPR 2018) in the layout of the release.

Skeletons are in the world (= depth camera) frame in millimetres; they are reordered to the
standard order and taken into the colour camera with the published extrinsics, then to metres.
Object poses are column-major 4x4 matrices (millimetres, acting on model vertices x 1000);
``obj_pose`` composes them with the extrinsics into one metre-unit transform of the ``.ply``
model (metres). Frame counts come from ``Subjects_info`` as the original loaders take them.

Presets (data, below): the action split of ``data_split_action_recognition.txt`` (frames with
an object pose) and FHB⁻, the subject split of obman_train (every listed sequence of the chosen
subjects, object frames only, milk excluded, hand within ``--contact-mm`` of the object).
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hodata import conventions, geometry, schema
from hodata.errors import SampleError, UsageError
from hodata.sources.base import (CONTACT_MM_OPTION, DEFAULT_CONTACT_MM, Candidates, CliOption, FilterOutcome,
                                 FilterStage, Preset, Source, SourceOptions)
from hodata.sources.reading import read_image

IMAGE_SIZE = (1920, 1080)
K_COLOUR = np.array([[1395.749023, 0.0, 935.732544], [0.0, 1395.749268, 540.681030], [0.0, 0.0, 1.0]])
R_DEPTH_TO_COLOUR = np.array([
    [0.999988496304, -0.00468848412856, 0.000982563360594],
    [0.00469115935266, 0.999985218048, -0.00273845880292],
    [-0.000969709653873, 0.00274303671904, 0.99999576807],
])
T_DEPTH_TO_COLOUR_MM = np.array([25.7, 1.22, 3.902])

SPLIT_FILE = "data_split_action_recognition.txt"
HAND_DIR = "Hand_pose_annotation_v1"
OBJECT_POSE_DIRS = ("Object_6D_pose_annotation_v1", "Object_6D_pose_annotation_v1_1")
OBJECT_MODEL_FOLDERS = {"juice_bottle": ("juice_bottle_model", "juice_model")}

# Object actions -> object; every other action has no object pose.
OBJECT_ACTIONS = {
    "open_juice_bottle": "juice_bottle", "close_juice_bottle": "juice_bottle", "pour_juice_bottle": "juice_bottle",
    "open_milk": "milk", "close_milk": "milk", "pour_milk": "milk",
    "put_salt": "salt",
    "open_liquid_soap": "liquid_soap", "close_liquid_soap": "liquid_soap", "pour_liquid_soap": "liquid_soap",
}
OBJECTS = ("juice_bottle", "liquid_soap", "milk", "salt")

_FHB_MINUS = {"halves": ("train", "test"), "exclude_objects": ("milk",)}
OBJECT_POSE_STAGE = FilterStage("object_pose", "the frame has a line in the sequence's object_pose.txt (object "
                                               "actions only)")
NO_MILK_STAGE = FilterStage("no_milk", "object is not milk (obman_train topology 0)",
                            params=(("excluded", _FHB_MINUS["exclude_objects"]),))
CONTACT_STAGE = FilterStage("contact", "min distance between the posed .ply vertices and the 21 joints, colour "
                                       "camera frame, <= contact_mm",
                            params=(("points", "joints"),), option_params=(("contact_mm", "contact_mm"),))
PRESETS = {
    "action-train": Preset("action-train", "action split, training half of the split file: frames with an object "
                                           "pose, all 4 objects, no distance filter",
                           filters=(OBJECT_POSE_STAGE,), params={"halves": ("train",)}),
    "action-test": Preset("action-test", "action split, test half of the split file: frames with an object pose, "
                                         "all 4 objects, no distance filter",
                          filters=(OBJECT_POSE_STAGE,), params={"halves": ("test",)}),
    "minus-train": Preset("minus-train", "FHB⁻ (obman_train subject split): Subjects 1, 3, 4, object frames, no milk, "
                                         "hand within --contact-mm of the object",
                          filters=(OBJECT_POSE_STAGE, NO_MILK_STAGE, CONTACT_STAGE),
                          params={**_FHB_MINUS, "subjects": ("Subject_1", "Subject_3", "Subject_4")}),
    "minus-test": Preset("minus-test", "FHB⁻ (obman_train subject split): Subjects 2, 5, 6, object frames, no milk, "
                                       "hand within --contact-mm of the object",
                         filters=(OBJECT_POSE_STAGE, NO_MILK_STAGE, CONTACT_STAGE),
                         params={**_FHB_MINUS, "subjects": ("Subject_2", "Subject_5", "Subject_6")}),
}
_SPLIT_LINE = re.compile(r"^(Subject_\d+)/([A-Za-z_]+)/(\d+)\s+(\d+)$")


def _parse_lines(path: Path, n_values: int, what: str) -> dict[int, np.ndarray | str]:
    """Frame index -> values (float64) or the reason the frame's line is unusable.

    A frame is the line's first number; an unparseable line is assumed to be frame (line - 1),
    the release's one-line-per-frame layout, so exactly that frame is rejected.
    """
    out: dict[int, np.ndarray | str] = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            where = f"{path}:{n}"
            try:
                vals = np.array([float(x) for x in parts], dtype=np.float64)
            except ValueError:
                out[n - 1] = f"{where}: non-numeric value in {what} line"
                continue
            if len(vals) != n_values or not np.isfinite(vals).all():
                frame = int(vals[0]) if len(vals) and float(vals[0]).is_integer() else n - 1
                out[frame] = (f"{where}: {what} line has {len(vals)} numbers, expected {n_values}"
                              if len(vals) != n_values else f"{where}: NaN/inf in {what} line")
                continue
            if not float(vals[0]).is_integer():
                out[n - 1] = f"{where}: frame index {parts[0]!r} is not an integer"
                continue
            out[int(vals[0])] = vals[1:]
    return out


@dataclass(frozen=True)
class FHBOptions(SourceOptions):
    contact_mm: float = DEFAULT_CONTACT_MM

    def check(self) -> None:
        object.__setattr__(self, "contact_mm", float(self.contact_mm))
        if not self.contact_mm > 0:
            raise UsageError(f"--contact-mm {self.contact_mm}: must be > 0")


class FHB(Source):
    name = "fhb"
    description = "FHB/FPHA: 6 subjects, 45 egocentric actions, 21-joint magnetic-sensor skeletons, 4 object poses"
    licence = ("FHB (First-Person Hand Action Benchmark) terms apply; check them before publishing anything derived "
               "from the dataset; shards stay local.")
    id_columns = {"subject": "string", "action": "string", "sequence": "string", "frame": "int64", "object": "string"}
    index_columns = {"action_class": "int64"}
    PRESETS = PRESETS
    Options = FHBOptions

    @staticmethod
    def is_root(path: Path) -> bool:
        return (path / HAND_DIR).is_dir() and (path / SPLIT_FILE).is_file()

    def __init__(self, root, options=None):
        super().__init__(root, options)
        if not self.is_root(self.root):
            raise self.not_a_tree(f"not an FHB tree (needs {HAND_DIR}/ and {SPLIT_FILE})")
        if not (self.root / "Subjects_info").is_dir():
            raise UsageError(f"--root {self.root}: Subjects_info/ missing (frame counts come from it)")
        present = [d for d in OBJECT_POSE_DIRS if (self.root / d).is_dir()]
        # Both names exist in the wild; with both present, v1 is the one FHB⁻ was defined on.
        self.object_pose_dir = present[0] if present else OBJECT_POSE_DIRS[0]
        if len(present) > 1:
            self.warnings.append(f"both {' and '.join(present)} exist; using {self.object_pose_dir}")
        self.derived["object_pose_dir"] = self.object_pose_dir

    @classmethod
    def cli_options(cls) -> list[CliOption]:
        return [CONTACT_MM_OPTION]  # shared with DexYCB, same meaning

    # --- tree -----------------------------------------------------------------
    def split_file(self) -> dict[str, list[tuple[str, str, str, int]]]:
        """{'train': [(subject, action, seq, class)], 'test': [...]}, in file order."""
        path = self.root / SPLIT_FILE
        halves: dict[str, list] = {"train": [], "test": []}
        current = None
        for n, line in enumerate(path.read_text().splitlines(), 1):
            line = line.strip()
            if not line:
                continue
            if line.startswith("Training"):
                current = "train"
                continue
            if line.startswith("Test"):
                current = "test"
                continue
            m = _SPLIT_LINE.match(line)
            if current is None or not m:
                raise UsageError(f"{path}:{n}: {line[:60]!r} is not 'Subject_N/action/seq class' under a "
                                 "Training/Test header")
            halves[current].append((m.group(1), m.group(2), m.group(3), int(m.group(4))))
        return halves

    @functools.lru_cache(maxsize=None)
    def frame_counts(self, subject: str) -> dict[tuple[str, str], int]:
        path = self.root / "Subjects_info" / f"{subject}_info.txt"
        counts = {}
        if not path.is_file():
            return counts
        for line in path.read_text().splitlines()[3:]:
            parts = line.split()
            if len(parts) == 3 and parts[1].isdigit() and parts[2].isdigit():
                counts[(parts[0], parts[1])] = int(parts[2])
        return counts

    def _seq_dir(self, base: str, row) -> Path:
        return self.root / base / row["subject"] / row["action"] / row["sequence"]

    @functools.lru_cache(maxsize=16)
    def _skeletons(self, path: Path) -> dict:
        return _parse_lines(path, 64, "skeleton")

    @functools.lru_cache(maxsize=16)
    def _poses(self, path: Path) -> dict:
        return _parse_lines(path, 17, "object pose") if path.is_file() else {}

    @staticmethod
    def _frame_values(read, path: Path, frame: int):
        """The parsed line of ``frame`` (None when the file has none); SampleError with file and
        line for an unreadable file or a malformed line."""
        try:
            v = read(path).get(frame)
        except OSError as e:
            raise SampleError(f"unreadable {path} ({e})") from None
        if isinstance(v, str):
            raise SampleError(v)
        return v

    def skeleton(self, row) -> np.ndarray:
        """21 joints, standard order, colour camera frame, metres."""
        path = self._seq_dir(HAND_DIR, row) / "skeleton.txt"
        v = self._frame_values(self._skeletons, path, row["frame"])
        if v is None:
            raise SampleError(f"{path}: no line for frame {row['frame']}")
        world_mm = conventions.reorder(v.reshape(21, 3), conventions.FHB_TO_STANDARD)
        return (world_mm @ R_DEPTH_TO_COLOUR.T + T_DEPTH_TO_COLOUR_MM) / 1000.0

    def object_pose(self, row) -> np.ndarray | None:
        """Metre-unit model -> colour camera transform, or None when the frame has no pose line."""
        if not row["object"]:
            return None
        path = self._seq_dir(self.object_pose_dir, row) / "object_pose.txt"
        v = self._frame_values(self._poses, path, row["frame"])
        if v is None:
            return None
        M = v.reshape(4, 4).T  # column-major in the file
        # X_col[mm] = R (A (1000 v) + b) + t  =>  X_col[m] = (R A) v + (R b + t) / 1000
        return geometry.rigid(R_DEPTH_TO_COLOUR @ M[:3, :3], (R_DEPTH_TO_COLOUR @ M[:3, 3] + T_DEPTH_TO_COLOUR_MM) / 1000.0)

    # --- planning -------------------------------------------------------------
    def enumerate(self, preset: Preset) -> Candidates:
        p = preset.params
        halves = self.split_file()
        subjects = p.get("subjects")
        cols = {c: [] for c in ("key", "object_id", *self.id_columns, "_action_class")}
        rejects = []
        for half in p["halves"]:
            for subject, action, seq, cls in halves[half]:
                if subjects is not None and subject not in subjects:
                    continue
                ident = {"subject": subject, "action": action, "sequence": seq}
                n = self.frame_counts(subject).get((action, seq))
                if n is None:
                    rejects.append({"key": None, **ident, "reason": f"whole sequence skipped: not listed in "
                                                                             f"Subjects_info/{subject}_info.txt"})
                    continue
                if n == 0:
                    rejects.append({"key": None, **ident, "reason": "whole sequence skipped: 0 frames"})
                    continue
                skel = self.root / HAND_DIR / subject / action / seq / "skeleton.txt"
                if not skel.is_file():
                    rejects.append({"key": None, **ident,
                                              "reason": f"whole sequence skipped: no hand annotation ({skel} missing)"})
                    continue
                obj = OBJECT_ACTIONS.get(action, "")
                cols["key"].extend(f"fhb_{subject}_{action}_{seq}_{f:04d}" for f in range(n))
                cols["object_id"].extend([obj] * n)
                cols["subject"].extend([subject] * n)
                cols["action"].extend([action] * n)
                cols["sequence"].extend([seq] * n)
                cols["frame"].extend(range(n))
                cols["object"].extend([obj] * n)
                cols["_action_class"].extend([cls] * n)
        return Candidates(cols, private=("_action_class",), rejects=rejects)

    def filter_rows(self, preset: Preset, rows, objects) -> list[FilterOutcome]:
        thr = self.options.contact_mm / 1000.0

        def in_contact(row, pose):
            if row["object"] not in objects:
                raise SampleError(objects.info.get("failed", {}).get(row["object"])
                                  or f"object model {row['object']} unavailable")
            return objects.min_distance(row["object"], pose, self.skeleton(row)) <= thr

        checks = {"object_pose": lambda row, pose: pose is not None,
                  "no_milk": lambda row, pose: row["object"] not in dict(NO_MILK_STAGE.params)["excluded"],
                  "contact": in_contact}
        out = []
        for row in rows:
            try:
                passed = 0
                pose = self.object_pose(row)
                for stage in preset.filters:
                    if not checks[stage.name](row, pose):
                        break
                    passed += 1
                out.append(FilterOutcome(passed))
            except SampleError as e:
                out.append(FilterOutcome(0, str(e)))
        return out

    def object_paths(self, object_ids) -> dict[str, Path]:
        paths = {}
        for o in object_ids:
            folders = OBJECT_MODEL_FOLDERS.get(o, (f"{o}_model",))
            cands = [self.root / "Object_models" / d / f"{d}.ply" for d in folders]
            paths[o] = next((c for c in cands if c.is_file()), cands[0])
        return paths

    # --- reading --------------------------------------------------------------
    def _colour_path(self, row) -> Path:
        return self._seq_dir("Video_files", row) / "color" / f"color_{row['frame']:04d}.jpeg"

    def input_files(self, row, extras=()) -> list[Path]:
        return [self._colour_path(row)]

    def read(self, row, extras=()) -> schema.Sample:
        j3 = self.skeleton(row)
        pose = self.object_pose(row)
        arrays = {"intrinsics": K_COLOUR, "joints3d": j3, "joints2d": geometry.project(j3, K_COLOUR)}
        if pose is not None:
            arrays["obj_pose"] = pose
        img = self._colour_path(row)
        image = read_image(img)
        return self.make_sample(row, img, IMAGE_SIZE, "the colour intrinsics are for 1920x1080 (use the "
                                "full-resolution videos; --max-side downscales)",
                                image=image, side="right", object_id=row["object"], arrays=arrays,
                                extra_meta={"action_class": int(row["_action_class"])})

    def manifest_extra(self, preset: Preset) -> dict:
        p = preset.params
        return {"fhb": {"split_file": SPLIT_FILE, "halves": list(p["halves"]),
                        "subjects": list(p["subjects"]) if "subjects" in p else None,
                        "object_pose_dir": self.object_pose_dir,
                        "world_to_colour": {"R": R_DEPTH_TO_COLOUR.tolist(), "t_mm": T_DEPTH_TO_COLOUR_MM.tolist()},
                        "native_joint_order": f"FHB, reordered with {list(conventions.FHB_TO_STANDARD)}",
                        "units": "skeleton and pose files in mm, .ply models in m; stored in m"}}
