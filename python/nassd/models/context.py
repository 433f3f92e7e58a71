"""DPSNet's context-aware cost aggregation: a dilated 2D network on each depth slice."""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from nassd.models.backend import SliceNet


class ContextAggregation(nn.Module):
    """cost'_d = cost_d + net(cat([ref_feat, cost_d])) for every plane d (DPSNet ``convs``).

    ``net`` is 7 conv3x3 layers, no bias, LeakyReLU(0.1) after each (the last included, as the
    authors), widths ``widths + (1,)``, run through ``slice_net(reduce="none")`` with the
    reference features as ``shared``.

    Args:
        feature_channels: channels of the reference features.
        widths: hidden widths ((128, 128, 128, 96, 64, 32): authors').
        dilations: one per layer, the output layer included ((1, 2, 4, 8, 16, 1, 1): authors').
    """

    def __init__(self, feature_channels: int, widths: Sequence[int] = (128, 128, 128, 96, 64, 32),
                 dilations: Sequence[int] = (1, 2, 4, 8, 16, 1, 1), ops: str = "fused",
                 checkpoint: bool = False):
        super().__init__()
        self.net = SliceNet(feature_channels + 1, tuple(widths) + (1,), dilations)
        self.ops, self.checkpoint = ops, checkpoint

    def forward(self, cost: torch.Tensor, ref_feat: torch.Tensor) -> torch.Tensor:
        """cost (B,1,D,h,w), ref_feat (B,C,h,w) -> refined cost (B,1,D,h,w)."""
        residual = self.net(cost, shared=ref_feat, reduce="none", ops=self.ops,
                            checkpoint=self.checkpoint)
        return cost + residual.to(cost.dtype)
