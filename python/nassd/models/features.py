"""The SPP feature extractor of PSMNet / DPSNet: 1/4-resolution features with pyramid context.

Layout (widths for ``base`` = 32, the authors'): a conv stem (3x conv3x3, the first with stride 2,
32 ch), residual stages layer1 (3 blocks, 32 ch), layer2 (16 blocks, stride 2, 64 ch), layer3
(3 blocks, 128 ch), layer4 (3 blocks, 128 ch, dilation 2); four branches average-pool layer4 over
32/16/8/4-pixel windows, reduce to 32 ch and upsample back; ``lastconv`` fuses
[layer2, layer4, branches] (320 ch) to ``out_channels``.

Resolution: every stride-2 conv (kernel 3, padding 1) puts output pixel i on input pixel 2i, so
with H, W divisible by 4 the features' pixel i sits exactly on image pixel 4i and ``K[:2] / 4``
is their intrinsics (DESIGN §2).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from nassd.models.backend import checkpointed


def convbn(cin: int, cout: int, kernel: int, stride: int, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (kernel - 1) // 2
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, pad, dilation, bias=False),
                         nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    """conv-bn-relu, conv-bn, plus the (projected) input; no ReLU after the sum, as PSMNet."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Sequential(convbn(cin, cout, 3, stride, dilation), nn.ReLU(inplace=True))
        self.conv2 = convbn(cout, cout, 3, 1, dilation)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                            nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + skip


def _stage(cin: int, cout: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    layers = [BasicBlock(cin, cout, stride, dilation)]
    layers += [BasicBlock(cout, cout, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class SPPFeatureExtractor(nn.Module):
    """Image (B,3,H,W) -> features (B,out_channels,H/4,W/4).

    Args:
        out_channels: feature channels (32 in DPSNet/NAS).
        base: width of the stem and layer1; layer2 is 2x, layer3/4 4x, branches 1x (32: authors').
        blocks: residual blocks of layer1..layer4 ((3, 16, 3, 3): authors').
        pool_sizes: average-pooling windows of the pyramid branches, in feature pixels. Windows
            are capped at half the feature map (rounded up) per axis, so every branch pools at
            least 2x2 cells: a single cell would carry no spatial context and breaks BatchNorm
            at batch size 1. (The authors' fixed windows need H/4 >= 32 and drop the rows and
            columns beyond the last whole window.)
        checkpoint: recompute each stage in backward instead of storing its activations, and
            keep nothing of the extractor but its input until its backward.
    """

    def __init__(self, out_channels: int = 32, base: int = 32,
                 blocks: Sequence[int] = (3, 16, 3, 3),
                 pool_sizes: Sequence[int] = (32, 16, 8, 4), checkpoint: bool = False):
        super().__init__()
        if len(blocks) != 4 or min(blocks) < 1:
            raise ValueError(f"blocks must be 4 positive counts (layer1..layer4), got {blocks}")
        self.out_channels = out_channels
        self.pool_sizes = tuple(int(p) for p in pool_sizes)
        self.checkpoint = checkpoint
        self.firstconv = nn.Sequential(
            convbn(3, base, 3, 2), nn.ReLU(inplace=True),
            convbn(base, base, 3, 1), nn.ReLU(inplace=True),
            convbn(base, base, 3, 1), nn.ReLU(inplace=True))
        self.layer1 = _stage(base, base, blocks[0], 1, 1)
        self.layer2 = _stage(base, 2 * base, blocks[1], 2, 1)
        self.layer3 = _stage(2 * base, 4 * base, blocks[2], 1, 1)
        self.layer4 = _stage(4 * base, 4 * base, blocks[3], 1, 2)
        self.branches = nn.ModuleList(
            nn.Sequential(convbn(4 * base, base, 1, 1), nn.ReLU(inplace=True))
            for _ in self.pool_sizes)
        fused = 2 * base + 4 * base + base * len(self.pool_sizes)
        self.lastconv = nn.Sequential(convbn(fused, 4 * base, 3, 1), nn.ReLU(inplace=True),
                                      nn.Conv2d(4 * base, out_channels, 1, bias=False))

    def _run(self, module: nn.Module, x: torch.Tensor) -> torch.Tensor:
        return checkpointed(self.checkpoint, module, module, x)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        # Under checkpointing the whole extractor is one more segment around the per-stage ones:
        # until its own backward it keeps only the image, not the stage boundaries (about 1 GB
        # per image at 3840x2160 in bf16, alive through the 3D backward where the peak is), for
        # one more forward of the 2D network.
        return checkpointed(self.checkpoint, self, self._stages, image)

    def _stages(self, image: torch.Tensor) -> torch.Tensor:
        x = self._run(self.firstconv, image)
        x = self._run(self.layer1, x)
        raw = self._run(self.layer2, x)
        skip = self._run(self.layer4, self._run(self.layer3, raw))
        h, w = skip.shape[-2:]
        pyramid = []
        for size, branch in zip(self.pool_sizes, self.branches):
            pooled = F.avg_pool2d(skip, (min(size, (h + 1) // 2), min(size, (w + 1) // 2)))
            pyramid.append(F.interpolate(branch(pooled), (h, w), mode="bilinear",
                                         align_corners=False))
        return self._run(self.lastconv, torch.cat([raw, skip] + pyramid, 1))
