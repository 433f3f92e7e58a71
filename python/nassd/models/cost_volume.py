"""Plane-sweep hypotheses, per-view cost volumes and DPSNet's 3D cost aggregation."""
from __future__ import annotations

from typing import Optional, Tuple, Union

import torch
import torch.nn as nn

from nassd.models.backend import checkpointed, compute_dtype, resolve_ops
from nassd.models.lean.layers import cost_head, residual_chain
from nassd.models.lean.sweep import sweep_block
from nassd.models.lean.split_conv import sweep_conv3d


def plane_depths(num_planes: int, mindepth: float, batch: int = 1, dtype=torch.float32,
                 device=None) -> torch.Tensor:
    """DPSNet's hypotheses, uniform in inverse depth: plane k of D at ``mindepth * D / k``.

    Plane 0 is the plane at infinity (``inf``); plane 1 the farthest finite one (``mindepth * D``),
    plane D-1 the nearest (``mindepth * D / (D-1)``). Returns (batch, D).
    """
    k = torch.arange(num_planes, dtype=dtype, device=device)
    return (mindepth * num_planes / k).expand(batch, num_planes).contiguous()


def scale_intrinsics(K: torch.Tensor, factor: float) -> torch.Tensor:
    """K for a tensor at 1/``factor`` of the image: ``K[:2] /= factor`` (DESIGN §2)."""
    K = K.clone()
    K[:, :2] = K[:, :2] / factor
    return K


def convbn_3d(cin: int, cout: int, kernel=3, stride=1, pad=1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, kernel, stride, pad, bias=False),
                         nn.BatchNorm3d(cout))


def _block(cin: int, cout: int, relu_out: bool) -> nn.Sequential:
    layers = [convbn_3d(cin, cout), nn.ReLU(inplace=True), convbn_3d(cout, cout)]
    if relu_out:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class CostAggregation(nn.Module):
    """DPSNet's 3D aggregation of one source view's plane-sweep volume.

    ``dres0`` (two conv-bn-relu) maps the volume to ``channels``; ``dres1..dres4`` are residual
    blocks (``x = dres_i(x) + x``); ``classify`` gives one matching cost per voxel.

    ``forward`` builds the volume itself, ``plane_sweep_volume(ref, src, K/4, K/4, src_T_ref,
    depths)``, so that under checkpointing the volume (the largest tensor of the model) lives
    only inside the first segment and is recomputed in backward instead of stored.

    ``efficient`` computes the same function with fewer volumes: in concat mode the first
    convolution reads the reference features as 2D maps and only the warped source half as a
    volume (:func:`~nassd.models.lean.split_conv.sweep_conv3d`; the 2C-channel volume never exists);
    under checkpointing dres1..dres4 and ``classify`` run as the layer groups of
    :mod:`~nassd.models.lean.layers`, which keep nothing of the volume's size between forward
    and backward (dres0's output is computed again from the sweep for their backward, dres4's
    is kept by the cost head) and free every volume as soon as it is used; and the
    features for NNet are returned as the pair (dres0 output, dres4 output) instead of their
    concatenation.

    Returns:
        cost (B,1,D,h,w) and features (B,2*channels,D,h,w) = [dres0 output; dres4 output], the
        aggregated volume the authors hand to NNet (``efficient``: the two halves as a tuple).
    """

    def __init__(self, in_channels: int, channels: int = 32, cost_mode: str = "concat",
                 groups: int = 1, ops: str = "fused", checkpoint: bool = False,
                 efficient: bool = False):
        super().__init__()
        resolve_ops(ops)
        self.efficient = efficient
        if cost_mode not in ("concat", "correlation"):
            raise ValueError(f"cost_mode must be 'concat' or 'correlation', got {cost_mode!r}")
        self.cost_mode, self.groups, self.ops, self.checkpoint = cost_mode, groups, ops, checkpoint
        volume_channels = 2 * in_channels if cost_mode == "concat" else groups
        self.dres0 = _block(volume_channels, channels, relu_out=True)
        self.dres = nn.ModuleList(_block(channels, channels, relu_out=False) for _ in range(4))
        self.classify = nn.Sequential(convbn_3d(channels, channels), nn.ReLU(inplace=True),
                                      nn.Conv3d(channels, 1, 3, 1, 1, bias=False))
        self.out_channels = 2 * channels

    def _first(self, ref, src, K, src_T_ref, depths):
        impl = resolve_ops(self.ops)
        if not (self.efficient and self.cost_mode == "concat"):
            volume = impl.plane_sweep_volume(ref, src, K, K, src_T_ref, depths,
                                             mode=self.cost_mode, groups=self.groups)
            return self.dres0(volume)
        warped = impl.plane_sweep_volume(ref, src, K, K, src_T_ref, depths, mode="warp")
        conv, bn = self.dres0[0]
        x = bn(sweep_conv3d(conv.weight, ref.to(warped.dtype), warped))
        for layer in list(self.dres0)[1:]:
            x = layer(x)
        return x

    def _residuals(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.dres:
            x = checkpointed(self.checkpoint, block, lambda t, b=block: b(t) + t, x)
        return x

    def forward(self, ref_feat: torch.Tensor, src_feat: torch.Tensor, K: torch.Tensor,
                src_T_ref: torch.Tensor, depths: torch.Tensor
                ) -> Tuple[torch.Tensor, Union[torch.Tensor, Tuple[torch.Tensor, torch.Tensor]]]:
        """ref_feat, src_feat (B,C,h,w); K (B,3,3) at the features' resolution; depths (B,D)."""
        ck = self.checkpoint
        if ck and self.efficient and torch.is_grad_enabled():
            x0, x0_again = sweep_block(self.dres0, resolve_ops(self.ops), self.cost_mode,
                                       self.groups, ref_feat, src_feat, K, src_T_ref, depths,
                                       compute_dtype(ref_feat), again=True)
            x = residual_chain(self.dres, x0, compute_dtype(x0), x0_again)
            cost = cost_head(self.classify, x, compute_dtype(x))
        else:
            x0 = checkpointed(ck, self.dres0, self._first, ref_feat, src_feat, K, src_T_ref,
                              depths)
            x = self._residuals(x0)
            cost = checkpointed(ck, self.classify, self.classify, x)
        return cost, ((x0, x) if self.efficient else torch.cat([x0, x], 1))


def voxel_coordinates(depths: torch.Tensor, K: torch.Tensor, height: int, width: int,
                      dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Reference-camera coordinates of every voxel of a plane sweep, finite at infinity.

    For pixel (u, v) on the plane at depth z the 3D point is ``X = z r``, ``r = K^-1 (u, v, 1)``;
    it is given as ``(X/Z, Y/Z, w / w_max)`` = (r_x, r_y, normalised inverse depth), with
    ``w = 1/z`` and ``w_max`` the largest inverse depth of the sample's planes. This is the
    point in the projective (inverse-depth) coordinates the sweep is uniform in: the plane at
    infinity is w = 0, and a scene plane ``n . X = d`` stays a plane,
    ``n_x r_x + n_y r_y + n_z = d w``, so its normal is still readable from the coordinates.
    (The authors' code used ``clamp(X / (2 D mindepth), -1, 1)``, which is inf/NaN-prone on
    the plane at infinity and saturates for far planes.)

    Args:
        depths: (B,D) plane depths (``inf`` allowed).
        K: (B,3,3) intrinsics at (height, width).
    Returns:
        (B,3,D,height,width).
    """
    rx, ry, w = voxel_coordinate_factors(depths, K, height, width, dtype)
    shape = (depths.shape[0], depths.shape[1], height, width)
    return torch.stack([rx.unsqueeze(1).expand(shape), ry.unsqueeze(1).expand(shape),
                        w.view(*shape[:2], 1, 1).expand(shape)], 1)


def voxel_coordinate_factors(depths: torch.Tensor, K: torch.Tensor, height: int, width: int,
                             dtype: Optional[torch.dtype] = None
                             ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The three channels of :func:`voxel_coordinates` before broadcasting to the volume.

    Returns ``r_x`` (B,height,width) (a function of u), ``r_y`` (B,height,width) (of v) and
    ``w / w_max`` (B,D) (of the plane).
    """
    dtype = dtype or K.dtype
    B, D = depths.shape
    K = K.to(dtype)
    fx, fy, cx, cy = (K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2])
    u = torch.arange(width, dtype=dtype, device=K.device).view(1, 1, width)
    v = torch.arange(height, dtype=dtype, device=K.device).view(1, height, 1)
    rx = ((u - cx.view(B, 1, 1)) / fx.view(B, 1, 1)).expand(B, height, width)
    ry = ((v - cy.view(B, 1, 1)) / fy.view(B, 1, 1)).expand(B, height, width)
    w = 1.0 / depths.to(dtype)
    return rx, ry, w / w.amax(1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
