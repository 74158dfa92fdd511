"""The batch contract between the loader (``hodata.stream``) and the model (``model.losses``,
``model.scoring``): what every batch holds, with shapes for a batch of B samples, crop side S
and P object points. Frames: every 3D value is in the *crop camera* frame (the sample's camera
rotated by ``crop_rotation``, then mirrored where ``flipped``), metres; 2D values are crop
pixels. A value the sample lacks is 0, never NaN, and its ``has_*`` mask is 0.

``Sample`` is one item before collation (numpy arrays, the same keys without the B axis);
``Batch`` is what a loader yields (torch tensors; strings as lists). Importing this module
needs neither torch nor numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypedDict

if TYPE_CHECKING:  # annotations only
    import torch


class Batch(TypedDict, total=False):
    image: "torch.Tensor"          # (B, 3, S, S) uint8 RGB; to_device makes it float RGB − 0.5
    K: "torch.Tensor"              # (B, 3, 3) intrinsics of the crop
    crop_rotation: "torch.Tensor"  # (B, 3, 3) R: crop camera = R · sample camera
    joints3d: "torch.Tensor"       # (B, 21, 3) m, standard joint order
    joints3d_rel: "torch.Tensor"   # (B, 21, 3) m, joints3d − root (0 without 3D joints)
    root3d: "torch.Tensor"         # (B, 3) m, the wrist (joint 0)
    joints2d: "torch.Tensor"       # (B, 21, 2) crop pixels
    hand_verts: "torch.Tensor"     # (B, 778, 3) m
    obj_points: "torch.Tensor"     # (B, P, 3) m, object-table surface points posed in the crop frame
    mano_pose: "torch.Tensor"      # (B, 48) as stored (its convention in ``mano_convention``)
    mano_betas: "torch.Tensor"     # (B, 10)
    mano_trans: "torch.Tensor"     # (B, 3)
    mano_to_cam: "torch.Tensor"    # (B, 4, 4) MANO frame -> crop camera
    has_hand3d: "torch.Tensor"     # (B,) float 0/1 masks
    has_root3d: "torch.Tensor"
    has_hand2d: "torch.Tensor"
    has_hand_verts: "torch.Tensor"
    has_obj_points: "torch.Tensor"
    has_mano: "torch.Tensor"
    flipped: "torch.Tensor"        # (B,) 1 where a left hand was mirrored into a right one
    index: "torch.Tensor"          # (B,) int64, eval mode: position in the outputs' index order
    bad_samples: "torch.Tensor"    # () samples skipped so far (train) / in this batch (eval)
    key: list[str]
    dataset: list[str]
    object_id: list[str]
    side: list[str]                # "right" for mirrored samples
    mano_convention: list[str]


STRING_KEYS = ("key", "dataset", "object_id", "side", "mano_convention")
# With LoaderConfig(device_decode=True) a batch has, instead of ``image`` until ``to_device`` makes
# it: ``jpeg`` (list of B bytes), ``crop_affine`` (B, 2, 3) float64 map from each image's pixels to
# the crop's, ``crop_jitter`` (B, 4) colour-jitter factors, ``crop_size`` (B,) int64 S
# (``hodata.crops.DEVICE_DECODE_KEYS``).
MASK_KEYS = ("has_hand3d", "has_root3d", "has_hand2d", "has_hand_verts", "has_obj_points", "has_mano")
