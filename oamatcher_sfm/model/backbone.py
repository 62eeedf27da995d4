"""Feature extractor: ResNet18 + FPN in the layout of LoFTR's ``ResNetFPN_8_2``.

A grayscale image (B, 1, H, W) gives coarse features at 1/8 (``block_dims[2]``
channels) and fine features at 1/2 (``block_dims[0]`` channels). The attribute
names are LoFTR's, so a LoFTR-format backbone state dict loads after
:func:`convert_loftr_state_dict` (which only strips the key prefix).

LoFTR key mapping (``<prefix>`` is ``matcher.backbone.`` in a LoFTR Lightning
checkpoint, ``backbone.`` in a bare LoFTR/kornia state dict, empty here):

=====================================  =======================================
LoFTR key                              this module
=====================================  =======================================
``<prefix>conv1.weight``               ``conv1.weight`` (7x7 stem, stride 2)
``<prefix>bn1.*``                      ``bn1.*``
``<prefix>layer{1,2,3}.{0,1}.conv{1,2}``  ``layer{1,2,3}.{0,1}.conv{1,2}``
``<prefix>layer{1,2,3}.{0,1}.bn{1,2}``    same
``<prefix>layer{2,3}.0.downsample.{0,1}`` same (1x1 stride-2 conv, BN)
``<prefix>layer3_outconv``             ``layer3_outconv`` (1x1, 1/8 lateral)
``<prefix>layer2_outconv{,2}``         same (1/4 lateral and 3x3-BN-LReLU-3x3)
``<prefix>layer1_outconv{,2}``         same (1/2 lateral and 3x3-BN-LReLU-3x3)
=====================================  =======================================
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .config import BackboneConfig

LOFTR_PREFIXES = ("matcher.backbone.", "backbone.")


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, padding=0, bias=False)


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """ResNet basic block; a 1x1 projection on the skip when the shape changes."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv3x3(cin, cout, stride)
        self.conv2 = _conv3x3(cout, cout)
        self.bn1 = nn.BatchNorm2d(cout)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                _conv1x1(cin, cout, stride), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


def _fuse(cin: int, cmid: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        _conv3x3(cin, cmid), nn.BatchNorm2d(cmid), nn.LeakyReLU(), _conv3x3(cmid, cout)
    )


class ResNetFPN(nn.Module):
    """ResNet18-FPN giving 1/8 coarse and 1/2 fine features (LoFTR ResNetFPN_8_2)."""

    def __init__(self, conf: BackboneConfig):
        super().__init__()
        d0, d1, d2 = conf.block_dims
        self.conv1 = nn.Conv2d(1, conf.initial_dim, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(conf.initial_dim)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(
            BasicBlock(conf.initial_dim, d0), BasicBlock(d0, d0)
        )
        self.layer2 = nn.Sequential(BasicBlock(d0, d1, 2), BasicBlock(d1, d1))
        self.layer3 = nn.Sequential(BasicBlock(d1, d2, 2), BasicBlock(d2, d2))
        self.layer3_outconv = _conv1x1(d2, d2)
        self.layer2_outconv = _conv1x1(d1, d2)
        self.layer2_outconv2 = _fuse(d2, d2, d1)
        self.layer1_outconv = _conv1x1(d0, d1)
        self.layer1_outconv2 = _fuse(d1, d1, d0)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``image`` (B, 1, H, W), H and W multiples of 8.

        Returns ``(coarse, fine)``: (B, block_dims[2], H/8, W/8) and
        (B, block_dims[0], H/2, W/2).
        """
        x0 = self.relu(self.bn1(self.conv1(image)))
        x1 = self.layer1(x0)  # 1/2
        x2 = self.layer2(x1)  # 1/4
        x3 = self.layer3(x2)  # 1/8
        c3 = self.layer3_outconv(x3)
        up3 = F.interpolate(c3, scale_factor=2.0, mode="bilinear", align_corners=True)
        c2 = self.layer2_outconv2(self.layer2_outconv(x2) + up3)
        up2 = F.interpolate(c2, scale_factor=2.0, mode="bilinear", align_corners=True)
        c1 = self.layer1_outconv2(self.layer1_outconv(x1) + up2)
        return c3, c1

    def fused(self) -> ResNetFPN:
        """A copy for inference with every BatchNorm folded into the conv before it.

        The copy computes the same function as this module in eval mode, with
        fewer memory passes; its state dict no longer has the BN keys.
        """
        out = copy.deepcopy(self).eval()
        pairs = [(out, "conv1", "bn1")]
        for layer in (out.layer1, out.layer2, out.layer3):
            for block in layer:
                pairs += [(block, "conv1", "bn1"), (block, "conv2", "bn2")]
                if block.downsample is not None:
                    pairs.append((block.downsample, "0", "1"))
        pairs += [(out.layer2_outconv2, "0", "1"), (out.layer1_outconv2, "0", "1")]
        for parent, conv_name, bn_name in pairs:
            conv, bn = getattr(parent, conv_name), getattr(parent, bn_name)
            setattr(parent, conv_name, fuse_conv_bn_eval(conv, bn))
            setattr(parent, bn_name, nn.Identity())
        return out


def convert_loftr_state_dict(
    state_dict: dict[str, torch.Tensor],
) -> dict[str, torch.Tensor]:
    """The backbone entries of a LoFTR-format state dict, keyed for :class:`ResNetFPN`.

    Keys under ``matcher.backbone.`` or ``backbone.`` are kept with the prefix
    stripped; other keys (LoFTR's transformer, fine module) are dropped. A
    state dict that already has bare backbone keys is returned as is.
    """
    out = {}
    for key, value in state_dict.items():
        for prefix in LOFTR_PREFIXES:
            if key.startswith(prefix):
                out[key[len(prefix) :]] = value
                break
    if not out:
        out = dict(state_dict)
    return out
