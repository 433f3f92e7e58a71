"""From a low-resolution matching cost to a full-resolution depth map (DPSNet's soft-argmin)."""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from nassd_ext.reference import plane_probability, upsample_to_image

from nassd.models.backend import resolve_ops

__all__ = ["soft_argmin_depth", "upsample_to_image", "plane_probability"]


def soft_argmin_depth(cost: torch.Tensor, depths: torch.Tensor, factor: int, ops: str = "fused",
                      return_probability: bool = False
                      ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Depth by soft-argmin over inverse depth, at ``factor`` times the cost's resolution.

    The cost (B,1,D,h,w) is upsampled over (h,w) (the "trilinear" upsampling of DPSNet keeps D,
    so it is bilinear per plane), turned into a distribution over planes by a softmax, and the
    expected inverse depth ``sum_k p_k / z_k`` is inverted (DPSNet: ``mindepth * D / E[k]``),
    clamped as ``nassd_ext.soft_argmin_depth`` says. Computed in float32 (float64 for float64
    input), also under autocast, by the op of ``ops`` (``"fused"``: no (B,D,H,W) tensor is kept).

    Args:
        return_probability: also return the (B,D,H,W) plane distribution, computed apart from the
            depth by ``nassd_ext.reference.plane_probability`` (it is for confidence maps and
            pictures, which need the whole volume anyway).

    Returns:
        depth (B,1,H,W) and the probability (B,D,H,W), or None unless asked for.
    """
    depth = resolve_ops(ops).soft_argmin_depth(cost, depths, factor)
    probability = plane_probability(cost, factor) if return_probability else None
    return depth, probability
