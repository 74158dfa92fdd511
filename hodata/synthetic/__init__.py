"""Synthetic dataset trees in the real on-disk layouts, and a synthetic MANO-shaped asset.

No real data exists on the development machines, and users want to try hodata before they
download anything: the generators write trees with the real folder, file and key names,
realistic values and small real images, with ground truth that tests can recompute
independently. ``hodata generate <dataset>`` and ``hodata demo`` use them; so do the tests.

``GENERATORS`` is the registry: dataset name -> module with ``generate(...)`` and
``from_cli(args)``. Adding a dataset means adding its source and its generator here.
"""

from __future__ import annotations

import importlib
import tempfile
import warnings
from pathlib import Path

GENERATORS = {
    "dexycb": "hodata.synthetic.dexycb",
    "ho3d": "hodata.synthetic.ho3d",
    "obman": "hodata.synthetic.obman",
    "fhb": "hodata.synthetic.fhb",
    "oakink": "hodata.synthetic.oakink",
}

# What each generator writes, for ``hodata generate --help`` (kept here, not in the modules, so
# the help does not import them).
WRITES = {
    "dexycb": ("calibration/, models/ and 2020MMDD-subject-NN/<sequence>/<camera serial>/ (color_*.jpg, "
               "aligned_depth_to_color_*.png, labels_*.npz, meta.yml) for --subjects (default: subject 01, its 100 "
               "sequences x 8 cameras), --frames per sequence (0: the real counts; --meta-only: no frame files)"),
    "ho3d": ("train.txt, evaluation.txt, train|evaluation/<SEQ>/{rgb,meta}/ and models/ (YCB meshes), --frames per "
             "sequence; --version v3: the v3 release's layout (JPEG frames, calibration/, manual_annotations/)"),
    "obman": ("OUT/obman/{train,val,test}/{rgb,segm,depth,meta}/ and OUT/ShapeNetCore.v2/<synset>/<model>/models/; "
              "6 / 2 / 3 samples times --frames, rendered hands (the synthetic MANO-shaped asset) and objects"),
    "fhb": ("data_split_action_recognition.txt, Subjects_info/, Hand_pose_annotation_v1/, Object_6D_pose_annotation_v1/, "
            "Object_models/ and Video_files/Subject_N/<action>/<seq>/color/ for a few subjects and actions"),
    "oakink": ("image/anno/ (seq_all.json, the SP0/SP1/SP2/split0_ho lists, hand_j, hand_v, cam_intr, obj_transf and "
               "torch-tensor general_info pickles), image/obj/ meshes and image/stream_release_v2/<seq>/<ts>/ PNGs "
               "of 5 sequences (one handover) x 4 cameras x --frames (default 2)"),
}


def generator(dataset: str):
    """The generator module of ``dataset``; KeyError for a dataset without one."""
    return importlib.import_module(GENERATORS[dataset])


def synthetic_mano_model(warn: bool = True):
    """The right-hand model of the synthetic MANO-*shaped* asset (a tube with MANO's array shapes,
    not a hand), cached in the user's cache directory — for demos and tests only."""
    from hodata import mano
    from hodata.files import cache_dir
    from hodata.synthetic import mano_synth

    d = cache_dir("synthetic_mano") or Path(tempfile.mkdtemp(prefix="hodata-synthetic-mano-"))
    if not (d / "MANO_RIGHT.pkl").is_file():
        mano_synth.write_synthetic_mano(d)
    if warn:
        warnings.warn("using the synthetic MANO-shaped test asset: for tests and demos only, not a hand model",
                      stacklevel=3)
    return mano.load_mano(d / "MANO_RIGHT.pkl")
