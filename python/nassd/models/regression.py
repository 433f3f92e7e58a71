"""From a low-resolution matching cost to a full-resolution depth map (DPSNet's soft-argmin)."""
from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F


def upsample_to_image(x: torch.Tensor, factor: int, mode: str = "bilinear") -> torch.Tensor:
    """Upsample (B,C,h,w) by an integer ``factor`` in the pixel convention of DESIGN §2.

    Feature pixel i sits on image pixel ``factor * i`` (stride-2 convs with padding 1), so image
    pixel v reads the feature map at ``v / factor``; beyond the last feature pixel the border is
    repeated. Implemented as a one-pixel replicate pad and an ``align_corners=True`` resize to
    ``factor * h + 1`` samples, cropped to ``factor * h``. (The authors used
    ``align_corners=False``, which shifts the result by 1.5 image pixels at factor 4.)
    """
    h, w = x.shape[-2:]
    padded = F.pad(x, (0, 1, 0, 1), mode="replicate")
    up = F.interpolate(padded, (factor * h + 1, factor * w + 1), mode=mode, align_corners=True)
    return up[..., :factor * h, :factor * w]


def soft_argmin_depth(cost: torch.Tensor, depths: torch.Tensor, factor: int
                      ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Depth by soft-argmin over inverse depth, at ``factor`` times the cost's resolution.

    The cost (B,1,D,h,w) is upsampled over (h,w) (the "trilinear" upsampling of DPSNet keeps D,
    so it is bilinear per plane), turned into a distribution over planes by a softmax, and the
    expected inverse depth ``sum_k p_k / z_k`` is inverted (DPSNet: ``mindepth * D / E[k]``).
    The expectation is clamped at 1% of the smallest finite plane's inverse depth, so a
    distribution concentrated on the plane at infinity gives a large but finite depth.
    Computed in float32 (float64 for float64 input), also under autocast.

    Returns:
        depth (B,1,H,W) and probability (B,D,H,W).
    """
    dtype = torch.float64 if cost.dtype == torch.float64 else torch.float32
    with torch.autocast(cost.device.type, enabled=False):
        logits = upsample_to_image(cost[:, 0].to(dtype), factor)
        probability = torch.softmax(logits, 1)
        inv = 1.0 / depths.to(dtype)  # inf -> 0
        floor = torch.where(inv > 0, inv, torch.full_like(inv, float("inf"))).amin(1) * 1e-2
        expected = (probability * inv.view(*inv.shape, 1, 1)).sum(1, keepdim=True)
        depth = 1.0 / torch.maximum(expected, floor.view(-1, 1, 1, 1))
    return depth, probability
