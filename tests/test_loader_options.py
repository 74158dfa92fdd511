"""Loader options that shape the crop do what they say, against the crop geometry computed by
hand: side = crop_scale x the hand box's longer side, times the augmentation's scale factor
N(1, scale_sigma) clipped to scale_clip; the crop's focal length is fx x crop_size / side."""

import cv2
import numpy as np
import pytest

from hodata import schema
from hodata.crops import crop_transform
from hodata.stream import LoaderConfig

FX, FY = 600.0, 590.0
BOX = (100.0, 120.0, 180.0, 170.0)  # 80 x 50 px: the longer side is 80


def _sample():
    K = np.array([[FX, 0, 320.0], [0, FY, 240.0], [0, 0, 1]])
    j3 = np.random.default_rng(0).normal(0, 0.03, (21, 3)) + [0.0, 0.0, 0.5]
    image = cv2.imencode(".png", np.zeros((480, 640, 3), np.uint8))[1].tobytes()
    return schema.make_sample(key="t_0", dataset="t", image=image, ids={}, side="right",
                              arrays={"intrinsics": K, "joints3d": j3, "hand_bbox": np.array(BOX)})


def _side(cfg, rng):
    _, _, K = crop_transform(_sample(), cfg, rng)
    assert K[1, 1] / K[0, 0] == pytest.approx(FY / FX)
    return cfg.crop_size * FX / K[0, 0]


@pytest.mark.parametrize("scale", [1.5, 2.2, 3.0])
def test_crop_scale_sets_the_side_from_the_longer_box_side(scale):
    assert _side(LoaderConfig(dirs=[], crop_scale=scale, crop_size=128), None) == pytest.approx(scale * 80)


def test_the_crop_is_centred_on_the_hand_box_and_without_one_on_the_image():
    """Without augmentation the crop is the square of side crop_scale x the box's longer side
    around the box's centre: the centre (140, 145) of BOX lands on the crop's centre S/2 and the
    square's corner (140 - 88, 145 - 88) on 0. Without a 2D box (NaN) it is the centred square of
    the image's short side: (320, 240) to S/2 and (80, 0) to 0. Worked by hand (found by mutmut:
    a box centre taken as (x0 + x1) / 3 passed every test)."""
    cfg = LoaderConfig(dirs=[], crop_scale=2.2, crop_size=128)
    for box, centre, corner in ((BOX, (140.0, 145.0), (52.0, 57.0)),
                                ((np.nan,) * 4, (320.0, 240.0), (80.0, 0.0))):
        sample = _sample()
        sample.arrays["hand_bbox"] = np.array(box)
        A, R, K = crop_transform(sample, cfg, None)
        np.testing.assert_allclose(A @ [*centre, 1.0], [64.0, 64.0], atol=1e-9)
        np.testing.assert_allclose(A @ [*corner, 1.0], [0.0, 0.0], atol=1e-9)
        np.testing.assert_array_equal(R, np.eye(3))
        s = 128 / (176.0 if box is BOX else 480.0)
        np.testing.assert_allclose(K, [[s * FX, 0, s * (320 - corner[0])], [0, s * FY, s * (240 - corner[1])], [0, 0, 1]])


def test_rotation_turns_the_camera_about_its_axis_by_the_drawn_angle():
    """The in-plane rotation is R = Rz(theta) = [[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]] with
    theta the third draw of the sample's generator (after the two centre-jitter draws and the
    scale's normal), uniform in [-rotation, rotation]; a proper rotation, and a 3D point
    projects through K_crop R onto the pixel the crop's A moves its image projection to
    (mutmut: a matrix [[c, s], [s, c]] passed, since image and targets moved alike)."""
    cfg = LoaderConfig(dirs=[], crop_size=64, rotation=1.0)
    sample = _sample()
    K0 = sample.arrays["intrinsics"]
    for seed in range(5):
        A, R, K = crop_transform(sample, cfg, np.random.default_rng(seed))
        replay = np.random.default_rng(seed)
        replay.uniform(-cfg.center_jitter, cfg.center_jitter, 2), replay.normal(1.0, cfg.scale_sigma)
        theta = replay.uniform(-1.0, 1.0)
        np.testing.assert_allclose(R, [[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]],
                                   atol=1e-12)
        X = np.array([0.03, -0.02, 0.5])
        u0 = K0 @ X
        u1 = K @ (R @ X)
        np.testing.assert_allclose(A @ [u0[0] / u0[2], u0[1] / u0[2], 1.0], u1[:2] / u1[2], atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
def test_2d_only_joints_are_moved_by_the_crop_and_mirrored_with_a_left_hand(side):
    """A sample with 2D joints and no 3D ones (NaN) gets its 2D joints moved by the crop's affine
    A, and for a left hand (flip_left) mirrored as the crop is: x -> S - 1 - x. Checked against
    A applied by hand (mutmut: with 3D joints present the projection is used instead, so no test
    reached this path's mirror; S - 2 there passed)."""
    from hodata.crops import process

    cfg = LoaderConfig(dirs=[], crop_size=64, rotation=0.7)  # a rotated crop: A is not diagonal
    sample = _sample()
    sample.side = side
    j2 = np.random.default_rng(2).uniform([100, 120], [180, 170], (21, 2))
    sample.arrays["joints2d"] = j2
    sample.arrays["joints3d"] = np.full((21, 3), np.nan)
    A, _, _ = crop_transform(sample, cfg, np.random.default_rng(3))  # the crop's first draws
    assert abs(A[0, 1]) > 0.1 * abs(A[0, 0])
    want = j2 @ A[:, :2].T + A[:, 2]
    if side == "left":
        want[:, 0] = 63 - want[:, 0]
    out = process(sample, None, cfg, np.random.default_rng(3), np.random.default_rng(1))
    np.testing.assert_allclose(out["joints2d"], want, atol=1e-4)


def test_scale_sigma_and_scale_clip_set_the_augmentation_scale():
    base = dict(dirs=[], crop_size=64, rotation=0.0, center_jitter=0.0)
    sides = [_side(LoaderConfig(**base, scale_sigma=0.0), np.random.default_rng(i)) for i in range(5)]
    assert sides == pytest.approx([2.2 * 80] * 5)                       # no spread: always 1
    pinned = [_side(LoaderConfig(**base, scale_clip=(1.25, 1.25)), np.random.default_rng(i)) for i in range(5)]
    assert pinned == pytest.approx([1.25 * 2.2 * 80] * 5)              # clipped to one value
    draws = np.array([_side(LoaderConfig(**base, scale_sigma=0.1, scale_clip=(0.0, 9.0)), np.random.default_rng(i))
                      for i in range(400)]) / (2.2 * 80)
    # N(1, 0.1) unclipped: the mean within 4 standard errors, the spread within 15 %
    assert abs(draws.mean() - 1.0) < 4 * 0.1 / 20 and 0.085 < draws.std() < 0.115
    wide = np.array([_side(LoaderConfig(**base, scale_sigma=0.3), np.random.default_rng(i)) for i in range(400)])
    assert wide.min() == pytest.approx(0.7 * 176) and wide.max() == pytest.approx(1.3 * 176)  # the default clip


def test_color_jitter_is_brightness_contrast_saturation_then_hue_step_by_step():
    """color_jitter (one affine map a pixel) against the documented steps done one by one in
    float64: brightness, contrast about the image mean, saturation about each pixel's grey,
    clip and truncate; then the hue, turned on OpenCV's 8-bit HSV by plain modular addition."""
    from hodata.crops import color_jitter

    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (64, 80, 3)).astype(np.uint8)
    img[:8] = 255  # saturated pixels: the clip matters
    for bf, cf, sf in ((1.0, 1.0, 1.0), (1.3, 0.7, 1.4), (0.6, 1.5, 0.4), (1.45, 1.45, 0.0)):
        x = img.astype(np.float64) * bf
        x = (x - x.mean()) * cf + x.mean()
        grey = x.mean(axis=2, keepdims=True)
        want = np.clip((x - grey) * sf + grey, 0, 255).astype(np.uint8)
        got = color_jitter(img, (bf, cf, sf, 0.0))
        d = np.abs(got.astype(int) - want.astype(int))
        assert d.max() <= 1 and (d > 0).mean() < 1e-3, (bf, cf, sf, d.max(), (d > 0).mean())  # float32 vs 64
        for shift in (-17.0, 25.0):
            hsv = cv2.cvtColor(got, cv2.COLOR_RGB2HSV)
            hsv[..., 0] = (hsv[..., 0].astype(int) + int(shift)) % 180
            np.testing.assert_array_equal(color_jitter(img, (bf, cf, sf, shift)), cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB))


def test_color_jitter_draws_span_the_documented_ranges():
    """jitter_factors draws brightness, contrast and saturation factors uniformly in [1 - x, 1 + x]
    and the hue shift in [-h, h] x 180 half-degrees, rounded: over 2,000 draws each range is
    filled to within 2 % at both ends, with a mean within 4 standard errors of its centre (a draw
    from [1 - x, 1] or a hue left unscaled fails; found by mutmut)."""
    from hodata.crops import jitter_factors

    jitter = (0.4, 0.3, 0.2, 0.1)
    rng = np.random.default_rng(11)
    draws = np.array([jitter_factors(jitter, rng) for _ in range(2000)])
    for col, (lo, hi) in enumerate([(0.6, 1.4), (0.7, 1.3), (0.8, 1.2), (-18.0, 18.0)]):
        d, width = draws[:, col], hi - lo
        assert lo <= d.min() < lo + 0.02 * width and hi - 0.02 * width < d.max() <= hi, (col, d.min(), d.max())
        assert abs(d.mean() - (lo + hi) / 2) < 4 * width / np.sqrt(12 * 2000), (col, d.mean())
    np.testing.assert_array_equal(draws[:, 3], np.round(draws[:, 3]))     # whole half-degrees
    assert jitter_factors((0.4, 0.3, 0.2, 0.0), rng)[3] == 0.0             # no hue jitter: no shift


def test_color_jitter_changes_the_colours_and_nothing_else():
    from hodata.crops import process

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (480, 640, 3)).astype(np.uint8)
    sample = _sample()
    sample.image = cv2.imencode(".png", img)[1].tobytes()
    out = {}
    for jitter in ((), (0.5, 0.5, 0.5, 0.15)):
        cfg = LoaderConfig(dirs=[], color_jitter=jitter, crop_size=64)
        out[jitter] = process(sample, None, cfg, np.random.default_rng(3), np.random.default_rng(1))
    plain, jit = out[()], out[(0.5, 0.5, 0.5, 0.15)]
    for k in ("K", "joints3d", "crop_rotation"):
        np.testing.assert_array_equal(plain[k], jit[k])  # the same geometric draws
    assert np.abs(plain["image"].astype(int) - jit["image"].astype(int)).mean() > 5
