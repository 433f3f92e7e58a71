"""The consistency module (paper §3.3): a residual UNet refining depth and normals jointly."""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F


def _double_conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.LeakyReLU(0.1, inplace=True))


class ConsistencyModule(nn.Module):
    """[depth, normal] (+ image) -> refined depth and normal, as a residual on the input.

    A UNet (``levels`` max-pool downsamplings, ``base * 2^l`` channels at level l, bilinear
    upsampling with skip connections) predicts a 4-channel residual: ``depth' = depth +
    max_depth * r_0``, ``normal' = normalize(normal + r_1:4)``. The depth enters divided by
    ``max_depth`` so the network sees numbers of order one. The last layer starts at zero, so an
    untrained module returns its input (stage 2 starts from the stage-1 result). Inputs of any
    size are padded (replicate) to a multiple of ``2^levels`` and the result is cropped back.

    Args:
        max_depth: depth normalisation (MVDNet: ``mindepth * num_planes``).
        base: channels at the first level.
        levels: number of downsamplings.
        with_image: also feed the reference image (3 more input channels).
    """

    def __init__(self, max_depth: float = 32.0, base: int = 32, levels: int = 4,
                 with_image: bool = False):
        super().__init__()
        self.max_depth, self.levels, self.with_image = float(max_depth), levels, with_image
        widths = [base * 2 ** l for l in range(levels + 1)]
        self.down = nn.ModuleList([_double_conv(4 + 3 * with_image, widths[0])] +
                                  [_double_conv(widths[l], widths[l + 1]) for l in range(levels)])
        self.up = nn.ModuleList(_double_conv(widths[l + 1] + widths[l], widths[l])
                                for l in reversed(range(levels)))
        self.out = nn.Conv2d(widths[0], 4, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, depth: torch.Tensor, normal: torch.Tensor,
                image: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """depth (B,1,H,W), normal (B,3,H,W), image (B,3,H,W) if ``with_image``.

        Returns refined depth (B,1,H,W) and unit normal (B,3,H,W).
        """
        if self.with_image and image is None:
            raise ValueError("image is required: the module was built with with_image=True")
        x = [depth / self.max_depth, normal] + ([image.to(depth.dtype)] if self.with_image else [])
        x = torch.cat(x, 1)
        H, W = x.shape[-2:]
        m = 2 ** self.levels
        x = F.pad(x, (0, -W % m, 0, -H % m), mode="replicate")
        skips = []
        for l, block in enumerate(self.down):
            x = block(x if l == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], 1))
        residual = self.out(x)[..., :H, :W].to(depth.dtype)
        refined_depth = depth + self.max_depth * residual[:, :1]
        refined_normal = F.normalize(normal + residual[:, 1:], dim=1, eps=1e-12)
        return refined_depth, refined_normal
