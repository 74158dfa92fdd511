"""Geometry, object distances and joint conventions against hand-computed values."""

import numpy as np
import pytest

from hodata import conventions, geometry
from helpers import schema_sample


def test_axis_angle_known_rotations():
    R = geometry.axis_angle_to_matrix([0, 0, np.pi / 2])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(geometry.axis_angle_to_matrix([0, 0, 0]), np.eye(3))
    R = geometry.axis_angle_to_matrix([np.pi, 0, 0])
    assert np.allclose(R, np.diag([1, -1, -1]))


def test_projection_by_hand():
    K = np.array([[600.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert np.allclose(geometry.project([[0.1, -0.2, 2.0]], K), [[320 + 30, 240 - 50]])


def test_kdtree_distance_equals_brute_force():
    from hodata.objects import ObjectTable

    rng = np.random.default_rng(3)
    V = rng.normal(size=(500, 3)) * 0.05
    table = ObjectTable(ids=["o"], vertices=[V], faces=[np.zeros((1, 3), int)], surface_points=np.zeros((1, 1, 3)))
    for _ in range(20):
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R *= np.sign(np.linalg.det(R))
        T = geometry.rigid(R, rng.normal(size=3))
        pts = geometry.transform_points(T, rng.normal(size=(21, 3)) * 0.1)
        posed = V @ R.T + T[:3, 3]
        brute = min(np.linalg.norm(posed - p, axis=1).min() for p in pts)
        assert table.min_distance("o", T, pts) == pytest.approx(brute, abs=1e-12)
        assert geometry.min_distance_brute(pts, posed) == pytest.approx(brute, abs=1e-12)


def test_kdtree_distance_with_a_scaled_pose():
    from hodata.objects import ObjectTable

    rng = np.random.default_rng(4)
    V = rng.normal(size=(300, 3))  # a unit-size normalised model, as ShapeNet's
    table = ObjectTable(ids=["o"], vertices=[V], faces=[np.zeros((1, 3), int)], surface_points=np.zeros((1, 1, 3)))
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R *= np.sign(np.linalg.det(R))
    T = geometry.rigid(0.17 * R, [0.01, -0.02, 0.6])
    pts = rng.normal(size=(21, 3)) * 0.1 + [0, 0, 0.6]
    posed = 0.17 * V @ R.T + T[:3, 3]
    brute = min(np.linalg.norm(posed - p, axis=1).min() for p in pts)
    assert table.min_distance("o", T, pts) == pytest.approx(brute, abs=1e-12)
    assert geometry.similarity_scale(T) == pytest.approx(0.17)
    np.testing.assert_allclose(geometry.invert_similarity(T) @ T, np.eye(4), atol=1e-12)
    s = schema_sample(obj_pose=T, intrinsics=np.eye(3))  # a scaled rotation is a valid pose
    assert s.flags["has_obj_pose"]


def test_reorder_lists_round_trip():
    for idx in (conventions.HO3D_TO_STANDARD, conventions.FHB_TO_STANDARD):
        assert sorted(idx) == list(range(21))
        inv = conventions.inverse_order(idx)
        x = np.arange(21)
        assert np.array_equal(conventions.reorder(conventions.reorder(x, idx), inv), x)
    assert conventions.inverse_order(conventions.HO3D_TO_STANDARD) == (
        0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20)
    assert len(conventions.BONES) == 20


def test_crop_box_is_centred_on_the_integer_centre_of_the_joint_box():
    from hodata import geometry

    # centre (20.55, 31.05) -> integer centre (20, 31) (floor, as the ObMan training code);
    # longer side 20.7 (x) -> half side 2.2 * 20.7 / 2 = 22.77
    x0, y0, x1, y1 = geometry.crop_box([10.2, 20.7, 30.9, 41.4])
    assert (x0 + x1) / 2 == pytest.approx(20.0) and (y0 + y1) / 2 == pytest.approx(31.0)
    assert x1 - x0 == pytest.approx(2.2 * 20.7) and y1 - y0 == pytest.approx(2.2 * 20.7)
    x0, y0, x1, y1 = geometry.crop_box([0.0, 0.0, 9.0, 30.0], scale=2.0)  # the longer side is y
    assert (x0 + x1) / 2 == 4.0 and (y0 + y1) / 2 == 15.0 and x1 - x0 == 60.0


def test_stacked_transforms_and_projections_equal_one_at_a_time():
    """transform_points and project take stacks (B transforms or intrinsics, B point sets), as
    the loader's batch_targets uses them; each row equals the single call, and a point by hand."""
    rng = np.random.default_rng(3)
    T = np.stack([geometry.rigid(geometry.axis_angle_to_matrix(rng.normal(size=3)), rng.normal(size=3))
                  for _ in range(4)])
    K = np.stack([np.array([[500.0 + i, 0, 320], [0, 510.0, 240], [0, 0, 1]]) for i in range(4)])
    pts = rng.normal(size=(4, 7, 3)) + [0, 0, 2]
    moved, seen = geometry.transform_points(T, pts), geometry.project(pts, K)
    assert moved.shape == (4, 7, 3) and seen.shape == (4, 7, 2)
    for b in range(4):
        np.testing.assert_array_equal(moved[b], geometry.transform_points(T[b], pts[b]))
        np.testing.assert_array_equal(seen[b], geometry.project(pts[b], K[b]))
        x, y, z = pts[b, 0]
        np.testing.assert_allclose(moved[b, 0], T[b, :3, :3] @ [x, y, z] + T[b, :3, 3], atol=1e-12)
        np.testing.assert_allclose(seen[b, 0], [K[b, 0, 0] * x / z + 320, 510.0 * y / z + 240], atol=1e-9)
