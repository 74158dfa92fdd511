"""One sample -> the model's crop and targets: numpy and OpenCV only (no torch), so the
geometry can be used and tested without the training extra.

``process(sample, objects, cfg, rng, point_rng)`` takes any config with the crop fields of
``hodata.stream.LoaderConfig`` (``crop_size``, ``crop_scale``, ``center_jitter``, ``scale_sigma``,
``scale_clip``, ``rotation``, ``color_jitter``, ``flip_left``, ``object_points``,
``reduced_decode``, ``region_decode``; ``device_decode`` optional). The crop is exact: the stored
3D joints project with the returned K onto the returned 2D joints, and the pixels are the source
warped by K_crop·R·K⁻¹. With ``device_decode`` the pixels are left to ``hodata.device_crops``:
the sample carries the JPEG and that warp instead.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from hodata import geometry, images, schema


def _rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def crop_transform(sample: schema.Sample, cfg, rng: np.random.Generator | None):
    """(A, R, K_crop) of a sample's crop.

    R rotates the camera about its optical axis (the in-plane rotation); the image of the
    rotated camera is H = K R K^-1 applied to the image (affine, exact also when fx != fy). The
    crop is the square of side ``side`` around H(centre), scaled to ``crop_size``: M. So the crop
    pixels are A = (M H)[:2] of the image, the 3D targets are R X, and K_crop = M K — the stored
    joints project onto the crop exactly.
    """
    a = sample.arrays
    box = a["hand_bbox"].astype(np.float64)
    if np.isfinite(box).all():
        x0, y0, x1, y1 = geometry.crop_box(box, cfg.crop_scale)
        centre, side = np.array([(x0 + x1) / 2, (y0 + y1) / 2]), max(x1 - x0, 1.0)
    else:  # no hand in 2D: the centred square of the short side
        centre, side = np.array([sample.width / 2, sample.height / 2]), float(min(sample.width, sample.height))
    theta = 0.0
    if rng is not None:
        centre = centre + rng.uniform(-cfg.center_jitter, cfg.center_jitter, 2) * side
        side = side * float(np.clip(rng.normal(1.0, cfg.scale_sigma), *cfg.scale_clip))
        theta = float(rng.uniform(-cfg.rotation, cfg.rotation))
    R = _rot_z(theta)
    K = a["intrinsics"].astype(np.float64)
    H = K @ R @ np.linalg.inv(K) if theta else np.eye(3)
    c = H @ np.array([centre[0], centre[1], 1.0])
    s = cfg.crop_size / side
    M = np.array([[s, 0.0, -s * (c[0] - side / 2)], [0.0, s, -s * (c[1] - side / 2)], [0.0, 0.0, 1.0]])
    return (M @ H)[:2], R, M @ K


_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def _source_box(A: np.ndarray, out_size: int, width: int, height: int, margin: int = 3):
    """(x0, y0, x1, y1): the pixels of a width x height image that warping by A into an
    out_size square reads, with ``margin`` pixels to spare (bilinear reads one pixel past a
    sample, and a region decode's outermost column is not the full decode's); None when the
    crop lies wholly outside the image."""
    (a, b, c), (d, e, f) = cv2.invertAffineTransform(A).tolist()
    n = out_size - 1
    xs = (c, a * n + c, b * n + c, (a + b) * n + c)  # the inverse map of the crop's corner pixels
    ys = (f, d * n + f, e * n + f, (d + e) * n + f)
    x0, x1 = max(math.floor(min(xs)) - margin, 0), min(math.ceil(max(xs)) + margin + 1, width)
    y0, y1 = max(math.floor(min(ys)) - margin, 0), min(math.ceil(max(ys)) + margin + 1, height)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def decode_for_crop(data: bytes, A: np.ndarray, reduced: bool = True, out_size: int | None = None,
                    image_size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(BGR image, affine from that image to the crop): only what the crop needs is decoded.

    * Reduced scale: when the crop shrinks the image by a factor >= 2 and the bytes are JPEG, the
      image is decoded at 1/r scale in the DCT domain (r = 2, 4 or 8, the largest that keeps the
      crop at or below the decoded resolution): libjpeg then skips most of the inverse transform
      and the warp reads r² fewer pixels. A reduced pixel u' covers full-resolution pixels
      r·u' … r·u' + r − 1, so its centre is r·u' + (r − 1)/2 (measured on a position-encoding
      JPEG: within 0.1 px).
    * Region: given the crop's side ``out_size`` and the image's (width, height), a JPEG is
      decoded only over the rectangle the warp reads (``images.decode_region``) — for a hand crop
      of a 640x480 frame about a sixth of the pixels. The warp of that rectangle gives the full
      decode's crop: every pixel it reads is the full decode's.

    The returned affine includes both maps, so the crop's geometry — and K_crop, which never sees
    the decoded size — is unchanged. PNG is always decoded in full (OpenCV's reduced PNG read
    subsamples without filtering)."""
    scale = math.sqrt(abs(A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]))  # crop pixels per source pixel
    is_jpeg = images.is_jpeg(data)
    r = 1
    if reduced and is_jpeg:
        for cand in (8, 4, 2):
            if scale * cand <= 1.0:
                r = cand
                break
    if r > 1:
        T = np.array([[r, 0.0, (r - 1) / 2], [0.0, r, (r - 1) / 2], [0.0, 0.0, 1.0]])
        A = (np.vstack([A, [0.0, 0.0, 1.0]]) @ T)[:2]
    if is_jpeg and out_size is not None and image_size is not None and images.REGION_DECODE:
        w, h = -(-image_size[0] // r), -(-image_size[1] // r)  # libjpeg rounds scaled sizes up
        box = _source_box(A, out_size, w, h)
        got = images.decode_region(data, box, image_size, r) if box is not None else None
        if got is not None:
            region, x, y = got
            A_region = A.copy()
            A_region[:, 2] += A[:, :2] @ np.array([x, y], dtype=np.float64)
            return region, A_region
    if r == 1:
        return images.decode(data, cv2.IMREAD_COLOR), A
    return images.decode(data, _REDUCED_FLAGS[r]), A


def process(sample: schema.Sample, objects, cfg, rng: np.random.Generator | None,
            point_rng: np.random.Generator, image_out: np.ndarray | None = None) -> dict:
    """One sample -> dict of numpy arrays (and strings) for the model. Given ``image_out``, a
    (3, S, S) uint8 array (a batch's slot), the crop's RGB planes are written there and the dict
    has no ``image``: the loader's workers crop straight into the batch they send."""
    a = sample.arrays
    A, R, K_crop = crop_transform(sample, cfg, rng)
    S = cfg.crop_size
    on_device = getattr(cfg, "device_decode", False)
    if on_device:  # hodata.device_crops decodes and warps where the batch goes; the same draws here
        crop = None
    else:
        img, A_img = decode_for_crop(sample.image, A, cfg.reduced_decode,
                                     S if cfg.region_decode else None, (sample.width, sample.height))
        crop = cv2.warpAffine(img, A_img, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    jitter = NO_JITTER
    if rng is not None and cfg.color_jitter:
        jitter = jitter_factors(cfg.color_jitter, rng)
        if crop is not None:
            crop = color_jitter(crop[..., ::-1], jitter)[..., ::-1]

    def cam(x):
        x = x.astype(np.float64)
        return x @ R.T

    j3 = cam(a["joints3d"])
    has_j3 = bool(np.isfinite(j3).all())
    has_root = bool(np.isfinite(j3[0]).all())
    if has_j3:
        q = j3 @ K_crop.T
        j2 = q[:, :2] / q[:, 2:]
    else:
        j2 = a["joints2d"].astype(np.float64)
        if np.isfinite(j2).all():
            j2 = (np.c_[j2, np.ones(len(j2))] @ np.vstack([A, [0, 0, 1]]).T)[:, :2]
    has_j2 = bool(np.isfinite(j2).all())
    verts = cam(a["hand_verts"])
    has_verts = bool(np.isfinite(verts).all())
    obj_pts = np.zeros((cfg.object_points, 3))
    has_obj = bool(sample.flags["has_obj_pose"] and objects is not None and sample.object_id in objects)
    if has_obj:
        pts = objects.get(sample.object_id)[2]
        pick = point_rng.choice(len(pts), size=cfg.object_points, replace=len(pts) < cfg.object_points)
        obj_pts = geometry.transform_points(a["obj_pose"], pts[pick]) @ R.T
    mano_to_cam = a["mano_to_cam"].astype(np.float64)
    if np.isfinite(mano_to_cam).all():
        mano_to_cam = geometry.rigid(R, np.zeros(3)) @ mano_to_cam

    def z(x):
        x = np.array(x, dtype=np.float32)
        x[np.isnan(x)] = 0.0
        return x

    flipped = bool(cfg.flip_left and sample.side == "left")
    if flipped:
        # Mirror the camera: X -> (-x, y, z), image columns reversed, c_x -> (S - 1) - c_x; the
        # stored 3D targets still project exactly onto the mirrored crop.
        if crop is not None:
            crop = crop[:, ::-1]
        mirror = np.array([-1.0, 1.0, 1.0])
        j3, verts, obj_pts = j3 * mirror, verts * mirror, obj_pts * mirror
        K_crop = K_crop.copy()
        K_crop[0, 2] = (S - 1) - K_crop[0, 2]
        if has_j3:
            q = j3 @ K_crop.T
            j2 = q[:, :2] / q[:, 2:]
        elif np.isfinite(j2).all():
            j2 = j2 * [-1.0, 1.0] + [S - 1, 0.0]
        if np.isfinite(mano_to_cam).all():
            mano_to_cam = np.diag([-1.0, 1.0, 1.0, 1.0]) @ mano_to_cam

    root = j3[0] if has_root else np.zeros(3)
    if on_device:
        # the JPEG and the map from its pixels to the crop's (the mirror included), for to_device
        A_crop = np.vstack([A, [0.0, 0.0, 1.0]])
        if flipped:
            A_crop = np.array([[-1.0, 0.0, S - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A_crop
        pixels = {"jpeg": sample.image, "crop_affine": A_crop[:2], "crop_jitter": np.asarray(jitter, np.float64),
                  "crop_size": np.int64(S)}
    else:
        # uint8 across the worker boundary and to the device (4x less to copy); to_device
        # normalises it where the model runs.
        pixels = {"image": rgb_planes(crop)} if image_out is None else {}
        if image_out is not None:
            rgb_planes(crop, image_out)
    return {
        **pixels,
        "K": z(K_crop), "joints3d": z(j3), "joints3d_rel": z(j3 - root if has_j3 else np.zeros((21, 3))),
        "root3d": z(root), "joints2d": z(j2), "hand_verts": z(verts), "obj_points": z(obj_pts),
        "mano_pose": z(a["mano_pose"]), "mano_betas": z(a["mano_betas"]), "mano_trans": z(a["mano_trans"]),
        "mano_to_cam": z(mano_to_cam), "crop_rotation": z(R),
        "has_hand3d": np.float32(has_j3), "has_root3d": np.float32(has_root), "has_hand2d": np.float32(has_j2),
        "has_hand_verts": np.float32(has_verts), "has_obj_points": np.float32(has_obj),
        "has_mano": np.float32(sample.flags["has_mano"]), "flipped": np.float32(flipped),
        "key": sample.key, "dataset": sample.dataset, "object_id": sample.object_id,
        "side": "right" if flipped else sample.side,
        "mano_convention": sample.mano_convention,
    }


def rgb_planes(bgr: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """BGR (H, W, 3) -> RGB (3, H, W), contiguous, in ``out`` when given: cv2.split writes
    straight into the planes (4x faster than numpy's strided copy)."""
    if out is None:
        out = np.empty((3, *bgr.shape[:2]), np.uint8)
    cv2.split(bgr, [out[2], out[1], out[0]])
    return out


NO_JITTER = (1.0, 1.0, 1.0, 0.0)  # brightness, contrast and saturation factors, hue shift (OpenCV units)


def jitter_factors(jitter, rng) -> tuple[float, float, float, float]:
    """The colour-jitter draws of one sample (brightness, contrast, saturation factors and the
    hue shift in OpenCV's half-degree units), in the order the stream has always drawn them."""
    b, c, s, h = jitter
    bf, cf, sf = rng.uniform(1 - b, 1 + b), rng.uniform(1 - c, 1 + c), rng.uniform(1 - s, 1 + s)
    shift = float(int(round(rng.uniform(-h, h) * 180))) if h else 0.0
    return float(bf), float(cf), float(sf), shift


def color_jitter(rgb: np.ndarray, factors) -> np.ndarray:
    """uint8 RGB with the jitter ``factors`` applied: brightness, contrast about the image mean,
    saturation about each pixel's grey, then the hue turned by ``shift`` half-degrees."""
    bf, cf, sf, shift = factors
    x = rgb.astype(np.float32)
    x *= bf
    mean = x.mean()
    x = (x - mean) * cf + mean
    grey = x.mean(axis=2, keepdims=True)
    x = (x - grey) * sf + grey
    x = np.clip(x, 0, 255).astype(np.uint8)
    if shift:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(shift)) % 180).astype(np.uint8)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return x
