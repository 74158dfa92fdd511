"""Decoding and cropping on the model's device, for ``LoaderConfig(device_decode=True)``: workers
send each sample's JPEG bytes and the affine from its pixels to the crop (``hodata.crops`` computes
it exactly as for the CPU crop, the mirror of a left hand included), and ``to_device`` turns them
into the crop there.

* Decoding: on CUDA with torchvision, its batched nvJPEG decoder (``torchvision.io.decode_jpeg``
  with ``device="cuda"``); otherwise — no GPU, no torchvision, PNG images — hodata's own decoder on
  the CPU, then a copy to the device.
* The crop: bilinear sampling of the image at the inverse affine of every crop pixel centre, zero
  outside — what ``cv2.warpAffine`` computes in the CPU path, here in float instead of OpenCV's
  1/32-pixel fixed point (pixels differ by a level or two where the image is sharp; K and every
  target are the CPU path's, to the bit).
* Colour jitter: the factors the CPU path would have drawn (sent with the sample), applied with
  the same formulas; the hue turn is done in float HSV rather than OpenCV's 8-bit HSV.

Returned images are float RGB − 0.5, like ``to_device``'s normalisation of uint8 crops.
"""

from __future__ import annotations

import cv2
import torch

from hodata import crops, images

KEYS = crops.DEVICE_DECODE_KEYS  # what a device_decode batch carries instead of image


def _torchvision_decode():
    try:
        from torchvision.io import ImageReadMode, decode_jpeg
    except Exception:  # noqa: BLE001 - not installed, or not importable beside this torch build
        return None
    return lambda datas, device: decode_jpeg(datas, mode=ImageReadMode.RGB, device=device)


def decode(jpegs: list[bytes], device: torch.device) -> list[torch.Tensor]:
    """(3, H, W) uint8 RGB tensors on ``device``: nvJPEG for JPEG batches on CUDA when torchvision
    can do it, hodata's CPU decoder for everything else."""
    nv = _torchvision_decode() if device.type == "cuda" else None
    if nv is not None and all(images.is_jpeg(d) for d in jpegs):
        return list(nv([torch.frombuffer(bytearray(d), dtype=torch.uint8) for d in jpegs], device))
    return [torch.from_numpy(crops.rgb_planes(images.decode(d, cv2.IMREAD_COLOR))).to(device) for d in jpegs]


def warp(image: torch.Tensor, affine: torch.Tensor, size: int) -> torch.Tensor:
    """(3, size, size) float crop of a (3, H, W) image: crop pixel (x, y) takes the bilinear
    sample of the image at affine⁻¹ (x, y) (pixel centres at integer coordinates), 0 outside."""
    _, h, w = image.shape
    A = torch.cat([affine.to(torch.float64), affine.new_tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)])
    inv = torch.linalg.inv(A)[:2]
    r = torch.arange(size, dtype=torch.float64, device=image.device)
    ys, xs = torch.meshgrid(r, r, indexing="ij")
    src = torch.stack([xs, ys, torch.ones_like(xs)], -1) @ inv.T.to(image.device)  # (S, S, 2) image pixels
    # grid_sample with align_corners=False puts pixel i's centre at (2i + 1) / n − 1
    grid = torch.stack([(2 * src[..., 0] + 1) / w - 1, (2 * src[..., 1] + 1) / h - 1], -1).to(torch.float32)
    return torch.nn.functional.grid_sample(image[None].to(torch.float32), grid[None], mode="bilinear",
                                           padding_mode="zeros", align_corners=False)[0]


def jitter(rgb: torch.Tensor, factors) -> torch.Tensor:
    """``hodata.crops.color_jitter`` on a (3, S, S) float tensor of uint8 values."""
    bf, cf, sf, shift = (float(f) for f in factors)
    x = rgb * bf
    mean = x.mean()
    x = (x - mean) * cf + mean
    grey = x.mean(dim=0, keepdim=True)
    x = ((x - grey) * sf + grey).clamp(0, 255).floor()  # numpy's astype(uint8) truncates
    if shift:
        x = _turn_hue(x, shift * 2.0)
    return x


def _turn_hue(rgb: torch.Tensor, degrees: float) -> torch.Tensor:
    """RGB (0..255) with every pixel's hue turned by ``degrees`` (saturation and value kept)."""
    r, g, b = rgb
    v, _ = rgb.max(0)
    c = v - rgb.min(0)[0]
    safe = torch.where(c > 0, c, torch.ones_like(c))
    h = torch.where(v == r, ((g - b) / safe) % 6, torch.where(v == g, (b - r) / safe + 2, (r - g) / safe + 4))
    h = torch.where(c > 0, h, torch.zeros_like(h))
    h = (h + degrees / 60.0) % 6
    k = torch.stack([(5 + h) % 6, (3 + h) % 6, (1 + h) % 6])
    return (v - c * torch.clamp(torch.minimum(k, 4 - k), 0, 1)).round()


def batch_crops(batch: dict, device: torch.device) -> torch.Tensor:
    """(B, 3, S, S) float RGB − 0.5 on ``device`` from a batch made with ``device_decode``."""
    decoded = decode(batch["jpeg"], device)
    size = int(batch["crop_size"][0])
    out = []
    for img, A, f in zip(decoded, batch["crop_affine"], batch["crop_jitter"]):
        crop = warp(img, A.to(device), size).round().clamp(0, 255)  # as cv2 rounds to uint8
        factors = tuple(f.tolist())
        if factors != crops.NO_JITTER:
            crop = jitter(crop, factors)
        out.append(crop)
    return torch.stack(out).div_(255.0).sub_(0.5)
