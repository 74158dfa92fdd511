"""OakInk-Image (Yang et al., CVPR 2022), public annotation release v2.1, in the layout of the release.

``--root`` is the toolkit's ``$OAKINK_DIR`` (the folder holding ``image/``). A sample is one
*hand sample* of a split list (``image/anno/...json``): the tuple ``[seq_id/timestamp, sbj_flag,
frame, cam_id]``; a handover frame is listed once per person (``sbj_flag`` 0 and 1), so it gives
two samples with their own keys and the same image. The five per-sample annotation pickles are
named by the tuple joined with ``__`` (``seq_id__timestamp__sbj_flag__frame__cam_id.pkl``):

* ``hand_j`` (21, 3) and ``hand_v`` (778, 3): camera frame (OpenCV), metres, joints already in
  the standard (OpenPose) order — the reorder list is the identity;
* ``cam_intr`` (3, 3): K of the 848 x 480 PNG; ``obj_transf`` (4, 4): object -> camera, applied
  to the mesh of ``image/obj/<obj_id>.obj`` **re-centred at its bounding-box centre** (the
  object table stores the re-centred vertices);
* ``general_info``: a dict of torch tensors (read without torch, ``safe_pickle``): the MANO pose
  as 16 world-frame quaternions (w, x, y, z), betas, and ``cam_extr`` (world -> camera). The
  camera-frame pose is the toolkit's: root ``aa(R_cw @ R(q_0))``, fingers ``aa(q_1..15)``
  (pytorch3d's conversion), ``flat_hand_mean=True``. The toolkit exports no translation; with
  ``--mano-dir`` it is ``hand_j[0] - J_rest(betas)[0]`` (MANO's wrist rotates about its rest
  joint), so MANO(pose, betas) + trans is the camera-frame hand; without, it is NaN.

Every hand is a right hand. Splits are the shipped lists (no seeds): SP0 views, SP1 subjects,
SP2 objects, SP0 hand-object (``split0_ho``); ``trainval`` is the official training set.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from hodata import geometry, schema
from hodata.errors import SampleError, UsageError
from hodata.sources.base import Candidates, Preset, Source
from hodata.sources.reading import checked_array, load_pickle_dict, load_pickle_value, read_image

IMAGE_SIZE = (848, 480)
CAMERAS = ("north_east_color", "south_east_color", "north_west_color", "south_west_color")
INTENTS = {"0001": "use", "0002": "hold", "0003": "liftup", "0004": "handover"}
ANNO_FOLDERS = ("hand_j", "hand_v", "cam_intr", "obj_transf", "general_info")
ANNOTATIONS = "image/anno"
_SEQ = re.compile(r"^(?P<obj>[A-Za-z0-9]+)_(?P<intent>\d{4})_(?P<subj>\d{4})(?:_(?P<recv>\d{4}))?$")
_TS = re.compile(r"^\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2}$")

# Split modes: the toolkit's mode_split name -> the folder key of its files.
SPLIT_KEYS = {"sp0": "split0", "sp1": "split1", "sp2": "split2", "sp0ho": "split0_ho"}
# hodata's part name -> the file the toolkit reads for that data_split.
SPLIT_FILES = {"trainval": "split/{key}/seq_train.json", "test": "split/{key}/seq_test.json",
               "train": "split_train_val/{key}/example_split_train.json",
               "val": "split_train_val/{key}/example_split_val.json"}
# Hand-sample counts of the documentation (toolkit docs/datasets.md); split0_ho has none of its
# own (the documentation repeats SP0's, but its lists are also filtered by hand-object distance).
OFFICIAL_SIZES = {
    "sp0": {"trainval": 232049, "train": 216579, "val": 15470, "test": 77330},
    "sp1": {"trainval": 192532, "train": 177490, "val": 6151, "test": 83503},
    "sp2": {"trainval": 230832, "train": 214630, "val": 16202, "test": 78547},
    "sp0ho": {},
}
_MODE_TEXT = {"sp0": "SP0 view split (one random view of each sequence is test)",
              "sp1": "SP1 subject split (5 subjects test, 1 val; cross-set handovers dropped)",
              "sp2": "SP2 object split (25 of the 100 objects test, 5 val)",
              "sp0ho": "SP0 for hand-object pose (split0_ho: frames with the hand within 5 mm of the object)"}
_PART_TEXT = {"trainval": "train+val, the official training set", "train": "the example train part",
              "val": "the example val part", "test": "the test list"}


def _presets() -> dict[str, Preset]:
    out = {}
    for mode, key in SPLIT_KEYS.items():
        for part, pattern in SPLIT_FILES.items():
            name = f"{mode}-{part}"
            out[name] = Preset(name, f"{_MODE_TEXT[mode]}: {_PART_TEXT[part]} (image/anno/{pattern.format(key=key)})",
                               official_size=OFFICIAL_SIZES[mode].get(part), params={"file": pattern.format(key=key)})
    out["all"] = Preset("all", "every hand sample of image/anno/seq_all.json, unfiltered", official_size=314404,
                        params={"file": "seq_all.json"})
    return out


PRESETS = _presets()


def info_str(seq: str, sbj_flag: int, frame: int, cam: int) -> str:
    """The annotation file stem of a sample tuple: its four items joined with ``__``, then every
    ``/`` replaced by ``__``."""
    return "__".join([seq, str(sbj_flag), str(frame), str(cam)]).replace("/", "__")


def decode_sequence(seq_id: str) -> dict:
    """Object id, intent and subject(s) of a sequence id (``A_B_C`` or, for a handover, ``A_B_C_D``)."""
    m = _SEQ.match(seq_id)
    if not m:
        raise SampleError(f"sequence id {seq_id!r} is not OBJ_INTENT_SUBJECT[_RECEIVER]")
    subjects = [m["subj"]] + ([m["recv"]] if m["recv"] else [])
    return {"object": m["obj"], "intent": INTENTS.get(m["intent"], m["intent"]), "subjects": subjects}


def _sample_tuple(item, where: str):
    if not (isinstance(item, list) and len(item) == 4 and isinstance(item[0], str)
            and all(isinstance(x, int) and not isinstance(x, bool) for x in item[1:])):
        raise SampleError(f"{where}: {str(item)[:80]} is not [seq_id/timestamp, sbj_flag, frame, cam_id]")
    seq, sbj, frame, cam = item
    parts = seq.split("/")
    if len(parts) != 2 or not _TS.match(parts[1]):
        raise SampleError(f"{where}: {seq!r} is not <seq_id>/<YYYY-MM-DD-HH-MM-SS>")
    if "__" in parts[0]:
        raise SampleError(f"{where}: sequence id {parts[0]!r} holds '__' (a pre-v2.1 annotation release; "
                          "hodata reads anno_v2.1)")
    if sbj not in (0, 1) or not 0 <= cam < len(CAMERAS) or frame < 0:
        raise SampleError(f"{where}: sbj_flag {sbj}, frame {frame}, cam_id {cam} out of range")
    return parts[0], parts[1], sbj, frame, cam


class OakInkImage(Source):
    name = "oakink"
    description = "OakInk-Image: multi-view video of right hands grasping 100 real objects, 848x480"
    licence = ("OakInk licence (annotations obtained through the authors' form; images and objects under the "
               "dataset's terms): not redistributable; keep converted shards local.")
    id_columns = {"sequence": "string", "sbj_flag": "int64", "frame": "int64", "cam_id": "int64"}
    index_columns = {"seq_id": "string", "timestamp": "string", "camera": "string", "subjects": "string",
                     "intent": "string", "handover": "bool", "category": "string"}
    PRESETS = PRESETS
    mano_capable = True
    object_recentre = "bbox"  # the toolkit re-centres every mesh at its bounding-box centre

    @staticmethod
    def is_root(path: Path) -> bool:
        return (path / ANNOTATIONS).is_dir() and (path / "image" / "stream_release_v2").is_dir()

    def __init__(self, root, options=None):
        super().__init__(root, options)
        if not self.is_root(self.root):
            raise self.not_a_tree("not an OakInk-Image tree (needs image/anno/ and image/stream_release_v2/; "
                                  "--root is the folder holding image/, the toolkit's OAKINK_DIR)")
        self.anno = self.root / ANNOTATIONS
        self.categories = self._categories()

    def _categories(self) -> dict[str, str]:
        """obj_id -> category, from OakInk-Shape's folders (shape/oakink_shape_v2/<category>/<obj_id>/)
        when that part is present; OakInk-Image itself records no category."""
        shape = self.root / "shape" / "oakink_shape_v2"
        if not shape.is_dir():
            self.warnings.append("no shape/oakink_shape_v2/: object categories are left empty")
            return {}
        return {o.name: c.name for c in sorted(shape.iterdir()) if c.is_dir() for o in sorted(c.iterdir()) if o.is_dir()}

    # --- planning -------------------------------------------------------------
    def _split_list(self, preset: Preset) -> list:
        path = self.anno / preset.params["file"]
        if not path.is_file():
            raise UsageError(f"--root {self.root}: {path.relative_to(self.root)} missing — the split lists come "
                             "with the v2.1 annotations (image/anno_v2.1.zip, 2022-10-18); an older anno.zip has none")
        try:
            items = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise UsageError(f"{path}: not a JSON list of samples ({e})") from None
        if not isinstance(items, list):
            raise UsageError(f"{path}: not a JSON list of samples")
        return items

    def enumerate(self, preset: Preset) -> Candidates:
        where = str(self.anno / preset.params["file"])
        items = self._split_list(preset)
        cols = {c: [] for c in ("key", "object_id", "sequence", "sbj_flag", "frame", "cam_id")}
        rejects, seen = [], set()
        for n, item in enumerate(items):
            try:
                seq_id, ts, sbj, frame, cam = _sample_tuple(item, f"{where} item {n}")
                seq = decode_sequence(seq_id)
            except SampleError as e:
                rejects.append({"key": f"oakink_item_{n}", "reason": str(e)})
                continue
            stem = info_str(f"{seq_id}/{ts}", sbj, frame, cam)
            if stem in seen:
                rejects.append({"key": f"oakink_{stem}", "reason": f"{where}: listed twice"})
                continue
            seen.add(stem)
            cols["key"].append(f"oakink_{stem}")
            cols["object_id"].append(seq["object"])
            cols["sequence"].append(f"{seq_id}/{ts}")
            cols["sbj_flag"].append(sbj)
            cols["frame"].append(frame)
            cols["cam_id"].append(cam)
        return Candidates(cols, rejects=rejects, total=len(items))

    def object_paths(self, object_ids) -> dict[str, Path]:
        folder = self.root / "image" / "obj"
        paths = {}
        for oid in object_ids:
            obj = folder / f"{oid}.obj"
            paths[oid] = obj if obj.is_file() else folder / f"{oid}.ply"  # the toolkit's fallback
        if paths and not folder.is_dir():
            raise UsageError(f"--root {self.root}: image/obj/ missing (the object meshes, image/obj.zip)")
        return paths

    # --- reading --------------------------------------------------------------
    def _anno_path(self, folder: str, row) -> Path:
        return self.anno / folder / f"{info_str(row['sequence'], row['sbj_flag'], row['frame'], row['cam_id'])}.pkl"

    def _image_path(self, row) -> Path:
        seq_id, ts = row["sequence"].split("/")
        return self.root / "image" / "stream_release_v2" / seq_id / ts / f"{CAMERAS[row['cam_id']]}_{row['frame']}.png"

    def input_files(self, row, extras=()) -> list[Path]:
        return [*(self._anno_path(f, row) for f in ANNO_FOLDERS), self._image_path(row)]

    def _array(self, folder: str, row, shape) -> np.ndarray:
        path = self._anno_path(folder, row)
        return checked_array({folder: load_pickle_value(path)}, folder, shape, path)

    def read(self, row, extras=()) -> schema.Sample:
        joints = self._array("hand_j", row, (21, 3))
        verts = self._array("hand_v", row, (778, 3))
        K = self._array("cam_intr", row, (3, 3))
        T_co = self._array("obj_transf", row, (4, 4))
        info_path = self._anno_path("general_info", row)
        for name, a in (("hand_j", joints), ("hand_v", verts)):
            if (a[:, 2] <= 0).any():
                raise SampleError(f"{self._anno_path(name, row)}: points behind the camera (z <= 0)")
        if np.abs(T_co[3] - [0, 0, 0, 1]).max() > 1e-6 or np.abs(T_co[:3, :3] @ T_co[:3, :3].T - np.eye(3)).max() > 1e-4:
            raise SampleError(f"{self._anno_path('obj_transf', row)}: not a rigid transform")
        info = load_pickle_dict(info_path, torch_tensors=True)
        hand = info.get("hand_anno")
        if not isinstance(hand, dict):
            raise SampleError(f"{info_path}: key 'hand_anno' missing")
        quats = checked_array(hand, "hand_pose", [(16, 4), (64,)], info_path).reshape(16, 4)
        norms = np.linalg.norm(quats, axis=1)
        if np.abs(norms - 1).max() > 1e-3:
            raise SampleError(f"{info_path}: hand_pose quaternions are not unit length (norms {norms.min():.4f}"
                              f"..{norms.max():.4f})")
        betas = checked_array(hand, "hand_shape", (10,), info_path)
        T_cw = checked_array(info, "cam_extr", (4, 4), info_path)
        root = geometry.matrix_to_axis_angle(T_cw[:3, :3] @ geometry.quaternion_to_matrix(quats[0]))
        pose = np.concatenate([root, geometry.quaternion_to_axis_angle(quats[1:]).reshape(-1)])
        arrays = {"intrinsics": K, "joints3d": joints, "joints2d": geometry.project(joints, K), "hand_verts": verts,
                  "mano_pose": pose, "mano_betas": betas, "mano_to_cam": np.eye(4), "obj_pose": T_co}
        if self._mano is not None:
            arrays["mano_trans"] = joints[0] - self._rest_wrist(betas)
        seq_id, ts = row["sequence"].split("/")
        seq = decode_sequence(seq_id)
        extra = {"seq_id": seq_id, "timestamp": ts, "camera": CAMERAS[row["cam_id"]],
                 "subjects": "+".join(seq["subjects"]), "intent": seq["intent"], "handover": len(seq["subjects"]) == 2,
                 "category": self.categories.get(row["object_id"], "")}
        img_path = self._image_path(row)
        return self.make_sample(row, img_path, IMAGE_SIZE, "expected 848x480", image=read_image(img_path),
                                side="right", object_id=row["object_id"], arrays=arrays,
                                mano_convention="oakink_aa48", extra_meta=extra)

    def _rest_wrist(self, betas) -> np.ndarray:
        """MANO's wrist joint of the rest pose with these betas: J_regressor @ (template + shapedirs·β)."""
        m = self._mano["right"]
        shaped = m.v_template + np.einsum("vck,k->vc", m.shapedirs[:, :, :len(betas)], betas)
        return m.J_regressor[0] @ shaped

    def manifest_extra(self, preset: Preset) -> dict:
        return {"oakink": {
            "annotation_release": "v2.1 (image/anno_v2.1.zip, 2022-10-18)",
            "sample": "one hand sample of the split list; a handover frame gives two (sbj_flag 0 and 1), one image",
            "object_pose": "obj_transf, applied to image/obj meshes re-centred at their bounding-box centre",
            "mano": "pose from general_info (world quaternions w,x,y,z -> camera-frame axis-angle as the toolkit), "
                    "flat_hand_mean=True; mano_trans = hand_j[0] - J_rest(betas)[0] with --mano-dir, else NaN",
            "categories": "from shape/oakink_shape_v2/<category>/<obj_id>/ when present, else empty"}}
