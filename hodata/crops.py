"""One sample -> the model's crop and targets: numpy and OpenCV only (no torch), so the
geometry can be used and tested without the training extra.

``process(sample, objects, cfg, rng, point_rng)`` takes any config with the crop fields of
``hodata.stream.LoaderConfig`` (``crop_size``, ``crop_scale``, ``center_jitter``, ``scale_sigma``,
``scale_clip``, ``rotation``, ``color_jitter``, ``flip_left``, ``object_points``,
``reduced_decode``, ``region_decode``; ``device_decode`` optional). The crop is exact: the stored
3D joints project with the returned K onto the returned 2D joints, and the pixels are the source
warped by K_crop·R·K⁻¹. With ``device_decode`` the pixels are left to ``hodata.device_crops``:
the sample carries the JPEG and that warp instead.

``process`` is ``crop_pixels`` (one sample's crop: ``crop_plan``, its geometry and random draws,
then ``render_crop``, its pixels) and ``batch_targets`` (the targets of a whole batch in numpy at
once: made one sample at a time, with the collation, they were about a quarter of a worker's
time, measured). The training workers call the three separately, each over a whole batch.
"""

from __future__ import annotations

import math
import threading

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
    s = cfg.crop_size / side
    # without a rotation H is the identity: the same values without the products by it
    H = K @ R @ np.linalg.inv(K) if theta else None
    c = H @ np.array([centre[0], centre[1], 1.0]) if theta else centre
    M = np.array([[s, 0.0, -s * (c[0] - side / 2)], [0.0, s, -s * (c[1] - side / 2)], [0.0, 0.0, 1.0]])
    return (M @ H)[:2] if theta else M[:2], R, M @ K


_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}

# render_crop decodes a region as BGRX (4) rather than BGR (3): OpenCV's bilinear warp is
# vectorised for four channels and not for three (a 256² crop: ~120 against ~165 µs a sample,
# one thread), each channel is interpolated on its own, so the three kept are the 3-channel
# warp's bit for bit, and the plane split of four channels is the faster one too (~10 against
# ~28 µs); the fourth byte costs the decoder ~15 µs. benchmarks/bench_loader.py sets 3 for its
# "before" row.
REGION_CHANNELS = 4

# Each thread's scratch arrays, reused crop after crop: the warp's output (every step after the
# warp copies out of it: the plane split, the jitter, the mirror; a fresh (S, S, 3) array a crop
# cost ~20 µs of allocation and page faults, measured at S = 256) and the sink for the fourth
# plane of a BGRX split.
_scratch = threading.local()


def _scratch_buffer(role: str, shape: tuple[int, ...]) -> np.ndarray:
    """This thread's uint8 array of ``shape`` for ``role``, made again only when the shape changes."""
    buf = getattr(_scratch, role, None)
    if buf is None or buf.shape != shape:
        buf = np.empty(shape, np.uint8)
        setattr(_scratch, role, buf)
    return buf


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
                    image_size: tuple[int, int] | None = None,
                    channels: int = 3) -> tuple[np.ndarray, np.ndarray]:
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
    subsamples without filtering). ``channels=4``: a region comes as BGRX (its fourth byte
    undefined; a full decode is still BGR), which OpenCV warps faster (``render_crop``)."""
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
        got = images.decode_region(data, box, image_size, r, channels) if box is not None else None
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
    """One sample -> dict of numpy arrays (and strings) for the model: ``crop_pixels`` and
    ``batch_targets`` of a batch of one. Given ``image_out``, a (3, S, S) uint8 array, the crop's
    RGB planes are written there and the dict has no ``image``."""
    pixels = crop_pixels(sample, cfg, rng, image_out)
    targets = batch_targets([sample], [pixels], [objects], cfg, [point_rng])
    one = {k: v[0] for k, v in targets.items()}
    return {**{k: v for k, v in pixels.items() if k in PIXEL_KEYS}, **one}


# What crop_pixels passes on into a sample's dict: the crop, or (device_decode) what
# hodata.device_crops makes it from.
DEVICE_DECODE_KEYS = ("jpeg", "crop_affine", "crop_jitter", "crop_size")
PIXEL_KEYS = ("image", *DEVICE_DECODE_KEYS)


def crop_pixels(sample: schema.Sample, cfg, rng: np.random.Generator | None,
                image_out: np.ndarray | None = None) -> dict:
    """The per-sample half of ``process``: ``crop_plan`` (the crop's geometry and random draws)
    then ``render_crop`` (its pixels), in one dict.

    Returns ``A`` (image -> crop affine), ``R``, ``K`` (the crop's intrinsics, mirrored where
    ``flipped``), ``flipped``, ``jitter`` (the colour-jitter draws, or None), and the pixels:
    ``image`` (3, S, S) uint8 RGB, or nothing when they were written into ``image_out``; with
    ``cfg.device_decode`` instead ``jpeg``, ``crop_affine`` (the map from its pixels to the
    crop's, the mirror included), ``crop_jitter`` and ``crop_size`` for ``hodata.device_crops``."""
    plan = crop_plan(sample, cfg, rng)
    plan.update(render_crop(sample, plan, cfg, image_out))
    return plan


def crop_plan(sample: schema.Sample, cfg, rng: np.random.Generator | None) -> dict:
    """A sample's crop without its pixels: ``A``, ``R``, ``K``, ``flipped`` and ``jitter`` (see
    ``crop_pixels``). Every random draw of a sample is made here, from ``rng`` in a fixed order:
    crop centre, scale, rotation, then colour jitter. The training workers plan a whole batch
    before rendering any of it: the Python of the planning and the C of the decoding then run
    each in a warm cache (measured in one process: 5-15 % less CPU a sample than alternating them)."""
    A, R, K_crop = crop_transform(sample, cfg, rng)
    jitter = jitter_factors(cfg.color_jitter, rng) if rng is not None and cfg.color_jitter else None
    flipped = bool(cfg.flip_left and sample.side == "left")
    if flipped:
        # Mirror the camera: X -> (-x, y, z), image columns reversed, c_x -> (S - 1) - c_x; the
        # stored 3D targets still project exactly onto the mirrored crop (batch_targets).
        K_crop = K_crop.copy()
        K_crop[0, 2] = (cfg.crop_size - 1) - K_crop[0, 2]
    return {"A": A, "R": R, "K": K_crop, "flipped": flipped, "jitter": jitter}


def render_crop(sample: schema.Sample, plan: dict, cfg, image_out: np.ndarray | None = None) -> dict:
    """The pixels of a ``crop_plan``: the source decoded where the crop needs it, warped by
    ``plan["A"]``, colour-jittered and mirrored as planned, as RGB planes — in ``image_out`` (a
    (3, S, S) uint8 array; then the dict is empty) or under ``image``. With ``cfg.device_decode``
    what ``hodata.device_crops`` makes them from instead (see ``crop_pixels``)."""
    A, jitter, S = plan["A"], plan["jitter"], cfg.crop_size
    if getattr(cfg, "device_decode", False):  # hodata.device_crops decodes and warps where the batch goes
        A_crop = np.vstack([A, [0.0, 0.0, 1.0]])
        if plan["flipped"]:
            A_crop = np.array([[-1.0, 0.0, S - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A_crop
        return {"jpeg": sample.image, "crop_affine": A_crop[:2],
                "crop_jitter": np.asarray(NO_JITTER if jitter is None else jitter, np.float64), "crop_size": np.int64(S)}
    img, A_img = decode_for_crop(sample.image, A, cfg.reduced_decode, S if cfg.region_decode else None,
                                 (sample.width, sample.height), channels=REGION_CHANNELS)
    dst = _scratch_buffer("warp", (S, S, img.shape[2])) if img.ndim == 3 and img.dtype == np.uint8 else None
    crop = cv2.warpAffine(img, A_img, (S, S), dst=dst, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    # Every step below keeps the crop contiguous: a reversed numpy view (crop[:, ::-1] for the
    # mirror, [..., ::-1] for the channel order) makes the plane split a strided copy, measured
    # 470 µs against 39 µs for a contiguous mirror and split of a 256² crop: a third of a worker's
    # time per mirrored (left-hand) sample.
    order = "bgr"
    if jitter is not None:
        to_rgb = cv2.COLOR_BGRA2RGB if crop.shape[2] == 4 else cv2.COLOR_BGR2RGB
        crop, order = color_jitter(cv2.cvtColor(crop, to_rgb), jitter), "rgb"
    if plan["flipped"]:
        crop = cv2.flip(crop, 1)
    if image_out is None:
        # uint8 across the worker boundary and to the device (4x less to copy); to_device
        # normalises it where the model runs.
        return {"image": rgb_planes(crop, order=order)}
    rgb_planes(crop, image_out, order=order)
    return {}


def _zeroed(x) -> np.ndarray:
    """float32, NaN -> 0: a value a sample lacks is 0 in a batch (its mask says so)."""
    x = np.array(x, dtype=np.float32)
    x[np.isnan(x)] = 0.0
    return x


def batch_targets(samples: list, pixels: list[dict], objects: list, cfg, point_rngs: list) -> dict:
    """The targets of B samples in their crops' frames, computed for the whole batch at once:
    (B, ...) float32 arrays (NaN -> 0, with ``has_*`` masks) and lists of strings. ``pixels``:
    each sample's ``crop_pixels``; ``objects``: each sample's object table (or None); the object
    points are drawn from each sample's ``point_rngs`` entry."""
    B, S, P = len(samples), cfg.crop_size, cfg.object_points
    A = np.zeros((B, 3, 3))
    A[:, :2] = [p["A"] for p in pixels]
    A[:, 2, 2] = 1.0
    R = np.stack([p["R"] for p in pixels])
    RT = np.ascontiguousarray(R.transpose(0, 2, 1))  # numpy's stacked matmul is 2.5x faster on it
    K = np.stack([p["K"] for p in pixels])
    flipped = np.array([p["flipped"] for p in pixels])
    mirror = np.where(flipped[:, None, None], np.array([-1.0, 1.0, 1.0]), 1.0)  # (B, 1, 3)
    # (X @ RT) * mirror == X @ (RT * mirror) bit for bit: the mirror only flips signs, which is
    # exact, and one product over the (B, 778, 3) vertices is saved
    RTm = RT * mirror

    def stacked(name):
        return np.stack([s.arrays[name] for s in samples], dtype=np.float64)

    j3 = stacked("joints3d") @ RT
    has_j3 = np.isfinite(j3).all(axis=(1, 2))
    has_root = np.isfinite(j3[:, 0]).all(axis=1)
    j3 = j3 * mirror
    projected = geometry.project(j3, K)
    # Without 3D joints, the stored 2D joints (where all are finite) go through the crop's map.
    j2 = stacked("joints2d")
    j2_finite = np.isfinite(j2).all(axis=(1, 2))
    moved = j2 @ A[:, :2, :2].transpose(0, 2, 1) + A[:, None, :2, 2]
    moved = np.where(flipped[:, None, None], moved * [-1.0, 1.0] + [S - 1, 0.0], moved)
    j2 = np.where(has_j3[:, None, None], projected, np.where(j2_finite[:, None, None], moved, j2))
    verts = stacked("hand_verts") @ RTm

    obj_pts = np.zeros((B, P, 3))
    has_obj = np.zeros(B, bool)
    for i, (s, objs, rng) in enumerate(zip(samples, objects, point_rngs)):
        pts = objs.get(s.object_id)[2] if s.flags["has_obj_pose"] and objs is not None and s.object_id in objs else ()
        if len(pts):
            pick = rng.choice(len(pts), size=P, replace=len(pts) < P)
            np.take(np.asarray(pts, np.float64), pick, axis=0, out=obj_pts[i])  # no temporary (half the time)
            has_obj[i] = True
    if has_obj.any():
        # posed then turned, in one product a sample: (X Rpᵀ + t) RTm = X (Rpᵀ RTm) + t RTm
        pose = stacked("obj_pose")
        M = np.ascontiguousarray(pose[:, :3, :3].transpose(0, 2, 1)) @ RTm
        t = pose[:, None, :3, 3] @ RTm
        if has_obj.all():  # the whole batch without the masked copies
            obj_pts = obj_pts @ M + t
        else:
            obj_pts[has_obj] = obj_pts[has_obj] @ M[has_obj] + t[has_obj]

    mano_to_cam = stacked("mano_to_cam")
    turn = np.zeros((B, 4, 4))
    turn[:, :3, :3] = R * mirror.transpose(0, 2, 1)  # the rotation, then the mirror of the rows
    turn[:, 3, 3] = 1.0
    mano_to_cam = np.where(np.isfinite(mano_to_cam).all(axis=(1, 2))[:, None, None], turn @ mano_to_cam, mano_to_cam)

    root = np.where(has_root[:, None], j3[:, 0], 0.0)
    rel = np.where(has_j3[:, None, None], j3 - root[:, None], 0.0)
    return {
        "K": _zeroed(K), "joints3d": _zeroed(j3), "joints3d_rel": _zeroed(rel), "root3d": _zeroed(root),
        "joints2d": _zeroed(j2), "hand_verts": _zeroed(verts), "obj_points": _zeroed(obj_pts),
        "mano_pose": _zeroed(stacked("mano_pose")), "mano_betas": _zeroed(stacked("mano_betas")),
        "mano_trans": _zeroed(stacked("mano_trans")), "mano_to_cam": _zeroed(mano_to_cam),
        "crop_rotation": _zeroed(R),
        "has_hand3d": has_j3.astype(np.float32), "has_root3d": has_root.astype(np.float32),
        "has_hand2d": np.isfinite(j2).all(axis=(1, 2)).astype(np.float32),
        "has_hand_verts": np.isfinite(verts).all(axis=(1, 2)).astype(np.float32),
        "has_obj_points": has_obj.astype(np.float32),
        "has_mano": np.array([s.flags["has_mano"] for s in samples], np.float32),
        "flipped": flipped.astype(np.float32),
        "key": [s.key for s in samples], "dataset": [s.dataset for s in samples],
        "object_id": [s.object_id for s in samples],
        "side": ["right" if f else s.side for s, f in zip(samples, flipped)],
        "mano_convention": [s.mano_convention for s in samples],
    }


def rgb_planes(image: np.ndarray, out: np.ndarray | None = None, order: str = "bgr") -> np.ndarray:
    """BGR (or, with ``order="rgb"``, RGB) (H, W, 3) -> RGB (3, H, W), contiguous, in ``out``
    when given: cv2.split writes straight into the planes (4x faster than numpy's strided
    copy). ``image`` should be contiguous: OpenCV copies a strided view element by element
    first. A fourth channel (BGRX, RGBX) is dropped."""
    if out is None:
        out = np.empty((3, *image.shape[:2]), np.uint8)
    planes = [out[2], out[1], out[0]] if order == "bgr" else [out[0], out[1], out[2]]
    if image.ndim == 3 and image.shape[2] == 4:
        planes.append(_scratch_buffer("spare_plane", image.shape[:2]))
    cv2.split(image, planes)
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
    saturation about each pixel's grey, then the hue turned by ``shift`` half-degrees.

    The three colour steps are one affine map of each pixel, applied in one pass: with m the
    image mean after brightness (bf times the mean of x) and g(x) a pixel's mean over its
    channels, brightness then contrast give y = bf·cf·x + m(1 − cf), and saturation about g(y)
    gives z = a·x + b·g(x) + m(1 − cf) with a = sf·bf·cf and b = bf·cf·(1 − sf): a 3 x 4 matrix
    for cv2.transform, in float32, then clipped and truncated to uint8 as the step-by-step form
    was. Measured at 256²: the same pixels as the step-by-step numpy form, 7-8x faster (it was
    two thirds of a worker's time per augmented sample). The hue turns through one lookup table
    on the H channel of OpenCV's HSV."""
    bf, cf, sf, shift = factors
    m = bf * float(np.mean(cv2.mean(rgb)[:3]))
    a, b = sf * bf * cf, bf * cf * (1.0 - sf)
    M = np.full((3, 4), b / 3.0)
    M[:, :3] += a * np.eye(3)
    M[:, 3] = m * (1.0 - cf)
    x = cv2.transform(rgb.astype(np.float32), M)
    np.clip(x, 0, 255, out=x)
    x = x.astype(np.uint8)
    if shift:
        lut = np.empty((1, 256, 3), np.uint8)
        lut[0, :, 0] = (np.arange(256) + int(shift)) % 180  # OpenCV's 8-bit hue runs 0..179
        lut[0, :, 1] = lut[0, :, 2] = np.arange(256)
        x = cv2.cvtColor(cv2.LUT(cv2.cvtColor(x, cv2.COLOR_RGB2HSV), lut), cv2.COLOR_HSV2RGB)
    return x
