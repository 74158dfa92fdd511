"""Scalar descriptors of a 21-joint hand pose (standard order, camera frame), for the index
and the statistics report: where the hand points and how much the fingers are bent.

* **Hand direction**: the unit vector from the wrist (0) to the middle-finger MCP (9).
  ``azimuth`` = atan2(x, z) (0 = pointing away from the camera, +90° = to the image's right),
  ``elevation`` = asin(−y) (+90° = pointing up in the image; the camera's y axis points down).
* **Palm view**: the angle between the palm normal and the direction from the wrist to the
  camera. The normal is (index MCP − wrist) × (little MCP − wrist) for a right hand, its negative
  for a left one, so 0° means the palm faces the camera and 180° the back of the hand does.
* **Finger flexion**: for each finger, the sum of the bend angles at its MCP, PIP and DIP joints
  (the angle between a bone and the next; 0 for a straight finger), averaged over the 5 fingers.
"""

from __future__ import annotations

import numpy as np

WRIST, INDEX_MCP, MIDDLE_MCP, LITTLE_MCP = 0, 5, 9, 17
FINGER_CHAINS = ((0, 1, 2, 3, 4), (0, 5, 6, 7, 8), (0, 9, 10, 11, 12), (0, 13, 14, 15, 16), (0, 17, 18, 19, 20))


FINGERS = np.array(FINGER_CHAINS)


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return None if not np.isfinite(n) or n < 1e-9 else v / n


def hand_direction_deg(joints3d) -> tuple[float, float]:
    """(azimuth, elevation) of the wrist → middle MCP direction in degrees; NaN without 3D joints."""
    j = np.asarray(joints3d, np.float64)
    d = _unit(j[MIDDLE_MCP] - j[WRIST])
    if d is None:
        return float("nan"), float("nan")
    return float(np.degrees(np.arctan2(d[0], d[2]))), float(np.degrees(np.arcsin(np.clip(-d[1], -1, 1))))


def palm_view_deg(joints3d, side: str = "right") -> float:
    """Angle (degrees) between the palm normal and the wrist → camera direction; NaN without 3D joints."""
    j = np.asarray(joints3d, np.float64)
    n = _unit(np.cross(j[INDEX_MCP] - j[WRIST], j[LITTLE_MCP] - j[WRIST]))
    to_cam = _unit(-j[WRIST])
    if n is None or to_cam is None:
        return float("nan")
    if side == "left":
        n = -n
    return float(np.degrees(np.arccos(np.clip(n @ to_cam, -1.0, 1.0))))


def finger_flexion_deg(joints3d) -> float:
    """Mean over the fingers of the summed bend angles at MCP, PIP and DIP (degrees); NaN without 3D joints."""
    j = np.asarray(joints3d, np.float64)
    bones = j[FINGERS[:, 1:]] - j[FINGERS[:, :-1]]          # (5 fingers, 4 bones, 3)
    length = np.linalg.norm(bones, axis=-1, keepdims=True)
    if not np.isfinite(length).all() or (length < 1e-9).any():
        return float("nan")
    u = bones / length
    cos = np.clip((u[:, :-1] * u[:, 1:]).sum(-1), -1.0, 1.0)  # (5, 3): consecutive bones
    return float(np.degrees(np.arccos(cos)).sum() / len(FINGER_CHAINS))
