"""Small geometric helpers shared by converters, statistics and the loader."""

from __future__ import annotations

import numpy as np


def rigid(R, t) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def transform_points(T, points) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points, or a stack of B transforms (B, 4, 4) to stacked
    points (B, N, 3)."""
    T = np.asarray(T, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    # numpy's stacked matmul is several times faster on a contiguous right-hand side
    return pts @ np.ascontiguousarray(np.swapaxes(T[..., :3, :3], -1, -2)) + T[..., None, :3, 3]


def invert_rigid(T) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (rotation transposed, not a general inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    return rigid(R.T, -R.T @ T[:3, 3])


def similarity_scale(T) -> float:
    """Uniform scale s of a similarity 4x4 whose 3x3 block is s * rotation (1 for a rigid one)."""
    return float(np.cbrt(np.linalg.det(np.asarray(T, dtype=np.float64)[:3, :3])))


def invert_similarity(T, scale: float | None = None) -> np.ndarray:
    """Inverse of a 4x4 whose 3x3 block is s * rotation: (1/s^2) R^T, exact for rigid poses too.
    ``scale``: s when the caller has it already (``similarity_scale(T)``)."""
    T = np.asarray(T, dtype=np.float64)
    A = T[:3, :3]
    s2 = (similarity_scale(T) if scale is None else scale) ** 2
    Ai = A.T / s2
    return rigid(Ai, -Ai @ T[:3, 3])


def axis_angle_to_matrix(rvec) -> np.ndarray:
    """Rodrigues' formula for one axis-angle vector (3,) -> (3, 3)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def quaternion_to_matrix(q) -> np.ndarray:
    """Unit quaternions (..., 4), **real part first** (w, x, y, z), -> rotation matrices (..., 3, 3).
    (scipy's ``Rotation.from_quat`` takes the real part last.)"""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def quaternion_to_axis_angle(q) -> np.ndarray:
    """Quaternions (..., 4), (w, x, y, z), -> axis-angle (..., 3) as pytorch3d computes it: angle
    2·atan2(|v|, w), not folded into [0, π] (a quaternion with w < 0 gives an angle above π —
    the same rotation)."""
    q = np.asarray(q, dtype=np.float64)
    v = q[..., 1:]
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    half = np.arctan2(norm, q[..., :1])
    angle = 2 * half
    small = np.abs(angle) < 1e-6
    # sin(half) / angle, with its Taylor series where the angle is tiny
    ratio = np.where(small, 0.5 - angle ** 2 / 48, np.sin(half) / np.where(small, 1.0, angle))
    return v / ratio


def matrix_to_quaternion(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (the candidate with the
    largest component, so it is well conditioned for every rotation)."""
    m = np.asarray(R, dtype=np.float64)
    t = np.trace(m)
    cands = np.array([[1 + t, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]],
                      [m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]],
                      [m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 - m[0, 0] + m[1, 1] - m[2, 2], m[1, 2] + m[2, 1]],
                      [m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 - m[0, 0] - m[1, 1] + m[2, 2]]])
    q = cands[int(np.argmax(np.diag(cands)))]
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_to_axis_angle(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> axis-angle (3,), angle in [0, π]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(R))


def project(points, K) -> np.ndarray:
    """Pinhole projection of camera-frame (N, 3) points with intrinsics K -> (N, 2) pixels, or
    of stacked points (B, N, 3) with B intrinsics (B, 3, 3) -> (B, N, 2)."""
    pts = np.asarray(points, dtype=np.float64)
    q = pts @ np.swapaxes(np.asarray(K, dtype=np.float64), -1, -2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[..., :2] / q[..., 2:3]


def min_distance_brute(a, b, chunk: int = 4096) -> float:
    """Minimum Euclidean distance between point sets a (N, 3) and b (M, 3), exhaustively."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    best = np.inf
    for s in range(0, len(b), chunk):
        d2 = ((a[:, None, :] - b[None, s : s + chunk, :]) ** 2).sum(-1)
        best = min(best, float(d2.min()))
    return float(np.sqrt(best))


def box_from_points(points2d) -> np.ndarray:
    """Axis-aligned box [x_min, y_min, x_max, y_max] of finite 2D points; NaN if none."""
    p = np.asarray(points2d, dtype=np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return np.full(4, np.nan)
    return np.array([p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()])


def crop_box(hand_bbox, scale: float = 2.2) -> np.ndarray:
    """Square crop [x0, y0, x1, y1] centred on the integer centre of a hand box, side = ``scale``
    x its longer side (the ObMan training code's crop). The one definition of the hand crop: the
    loader crops with it and ``hodata inspect`` draws it."""
    b = np.asarray(hand_bbox, dtype=np.float64)
    c = np.floor((b[:2] + b[2:]) / 2)
    half = scale * max(b[2] - b[0], b[3] - b[1]) / 2
    return np.array([c[0] - half, c[1] - half, c[0] + half, c[1] + half])
