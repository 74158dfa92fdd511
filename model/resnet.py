"""ResNet-18 in plain torch with torchvision's parameter names, so a user-supplied ImageNet
file (``resnet18-f37072fd.pth``) loads with ``strict=True``."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from hodata.files import sha256_file

IMAGENET_SHA256_PREFIX = "f37072fd"  # IMAGENET1K_V1, the 8 hex digits of the file name


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + idt)


class ResNet18(nn.Module):
    """Returns the 512-d globally pooled feature (``fc`` is kept only so the file loads)."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512, 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)


class BackboneWeightsError(ValueError):
    """A backbone weight file that is not the one asked for, or not readable as one."""


def load_backbone_weights(net: ResNet18, path, expected_prefix: str | None = IMAGENET_SHA256_PREFIX,
                          allow_other: bool = False) -> str:
    """Load a torchvision-format state dict (strict); returns the file's sha256.

    A file whose hash does not start with ``expected_prefix`` is refused (BackboneWeightsError)
    unless ``allow_other`` (config ``allow_other_backbone_weights: true``: another ResNet-18 is
    intended), and then only warned about; a file that is not a plain state dict, or whose
    tensors do not fit ResNet-18, is refused with the reason."""
    path = Path(path)
    digest = sha256_file(path)
    if expected_prefix and not digest.startswith(expected_prefix):
        msg = f"{path}: sha256 {digest[:8]}… is not the ImageNet ResNet-18 ({expected_prefix}…)"
        if not allow_other:
            raise BackboneWeightsError(msg + "; set allow_other_backbone_weights: true to use it anyway")
        warnings.warn(msg, stacklevel=2)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file raises many kinds
        raise BackboneWeightsError(f"{path}: not a readable weight file ({type(e).__name__})") from None
    if not isinstance(state, dict):
        raise BackboneWeightsError(f"{path}: not a state dict but {type(state).__name__}")
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        lines = str(e).strip().splitlines()
        raise BackboneWeightsError(f"{path}: does not fit ResNet-18 ({(lines[1] if len(lines) > 1 else lines[0]).strip()})") from None
    return digest
