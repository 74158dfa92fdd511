"""The one place for hodata's conventions: units, camera frame, joint orders, MANO tags.

Everything stored in a shard is in the canonical convention:

* camera frame OpenCV (x right, y down, z forward; points in front have z > 0);
* metres for every 3D quantity, pixels for 2D quantities and intrinsics;
* 21 hand joints in the standard order (``JOINT_NAMES``), root = joint 0 (wrist).

Reorder lists are applied as ``canon[i] = native[idx[i]]``.
"""

from __future__ import annotations

import numpy as np

NUM_JOINTS = 21
NUM_HAND_VERTS = 778
ROOT_JOINT = 0

JOINT_NAMES = (
    "wrist",
    "thumb_mcp", "thumb_pip", "thumb_dip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)

# Parent of each joint in the standard order (-1 for the root); bones for drawing.
JOINT_PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)
BONES = tuple((p, c) for c, p in enumerate(JOINT_PARENTS) if p >= 0)

# Native joint orders -> standard order (canon = native[idx]).
# MANO 16 joints + 5 tips (thumb, index, middle, ring, little) = the HO-3D order.
MANO_TO_STANDARD = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
HO3D_TO_STANDARD = MANO_TO_STANDARD
FHB_TO_STANDARD = (0, 1, 6, 7, 8, 2, 9, 10, 11, 3, 12, 13, 14, 4, 15, 16, 17, 5, 18, 19, 20)


def inverse_order(idx) -> tuple[int, ...]:
    """The reorder list that undoes ``idx`` (its argsort): ``native = canon[inverse]``."""
    return tuple(int(i) for i in np.argsort(np.asarray(idx)))


def reorder(joints, idx):
    """Apply a reorder list along the first axis: ``out[i] = joints[idx[i]]``."""
    return np.asarray(joints)[list(idx)]


# OpenGL camera (x right, y up, z backward) <-> OpenCV camera; its own inverse.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])

# MANO parameter conventions as stored in `mano_pose` / `mano_betas` / `mano_trans`.
# `mano_to_cam` (per sample) takes the MANO layer's output (metres, with the stored
# translation added) into the sample's OpenCV camera frame.
MANO_CONVENTIONS = {
    "none": {
        "description": "no MANO parameters; mano_* arrays are NaN",
    },
    "dexycb_pca45": {
        "description": "DexYCB pose_m: 3 global axis-angle + 45 PCA coefficients (all 45 components), "
        "flat_hand_mean=False, betas of the subject's mano.yml, trans in metres; output already in the camera frame",
        "pose_format": "axisangle3+pca45",
        "flat_hand_mean": False,
        "tips": "manopth",
    },
    "ho3d_aa48": {
        "description": "HO-3D handPose: 48 axis-angle (3 global + 15x3), flat_hand_mean=True, "
        "handBeta, handTrans in metres; MANO output is in the OpenGL camera frame",
        "pose_format": "axisangle48",
        "flat_hand_mean": True,
        "tips": "ho3d_v2",
    },
    "ho3d_v3_aa48": {
        "description": "HO-3D v3 handPose: as ho3d_aa48 (48 axis-angle, flat_hand_mean=True, handBeta, handTrans "
        "in metres, OpenGL camera frame); fingertips of the v3-era toolkit",
        "pose_format": "axisangle48",
        "flat_hand_mean": True,
        "tips": "ho3d_v3",
    },
    "obman_grasp_aa48": {
        "description": "ObMan hand_pose: 48 axis-angle (3 global + 45) of the GraspIt grasp, flat_hand_mean=True "
        "convention, hand_trans in metres; the grasp frame is not the camera, so mano_to_cam is NaN (unknown) "
        "and betas are not given; supervise with joints3d / hand_verts",
        "pose_format": "axisangle48",
        "flat_hand_mean": True,
        "tips": "manopth",
    },
    "oakink_aa48": {
        "description": "OakInk-Image general_info hand_pose: 16 world-frame quaternions (w, x, y, z) converted "
        "as the toolkit does (root aa(R_cw @ R(q_0)), fingers aa(q_1..15)) to 48 axis-angle in the camera frame, "
        "flat_hand_mean=True, hand_shape betas; mano_trans = hand_j[0] - J_rest(betas)[0] (camera frame, NaN "
        "without --mano-dir); mano_to_cam is the identity",
        "pose_format": "axisangle48",
        "flat_hand_mean": True,
        "tips": "manopth",
    },
}

# Fingertip vertex ids (thumb, index, middle, ring, little) per tip set.
MANO_TIP_IDS = {
    "manopth": (745, 317, 444, 556, 673),
    "manopth_left": (745, 317, 445, 556, 673),
    "ho3d_v2": (728, 353, 442, 576, 694),  # the HO-3D v2 annotation code
    "ho3d_v3": (744, 333, 444, 555, 672),  # the ho3d toolkit of the v3 / H2O-3D era (2022)
}

SIDES = ("right", "left")
