"""NNet: surface normals from a plane-sweep cost volume (paper §3.2), as a reusable head."""
from __future__ import annotations

from typing import Sequence, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from nassd.models.backend import SliceNet, checkpointed, compute_dtype, resolve_ops
from nassd.models.cost_volume import convbn_3d, voxel_coordinate_factors, voxel_coordinates
from nassd.models.lean.stem import nnet_stem
from nassd.models.lean.split_conv import coordinate_conv3d, split_conv3d
from nassd.models.regression import upsample_to_image

PAPER_DILATIONS = (1, 2, 4, 6, 8, 1, 1)
AUTHORS_DILATIONS = (1, 2, 4, 8, 16, 1, 1)


class NormalHead(nn.Module):
    """Normal map from any cost volume (B,C,D,h,w) with known plane depths and intrinsics.

    The voxel coordinates (:func:`~nassd.models.cost_volume.voxel_coordinates`, 3 channels) are
    concatenated to the volume; two conv-bn-relu 3D layers (``wc0``) map it to ``channels``; three
    conv-bn-relu layers with kernel (2,3,3) and stride (2,1,1) halve the depth axis three times
    (D -> D/8 slices, D >= 8); ``slice_net(reduce="normalized_sum")`` runs 7 conv3x3 layers (no
    bias, LeakyReLU 0.1, ``dilations``) on every slice, sums the slices and L2-normalises: the
    normal map at the volume's resolution. Optionally upsampled (bilinear) and renormalised.

    Args:
        in_channels: C of the volumes it will get (MVDNet: 64, dres0 and dres4 outputs).
        channels: width of the 3D layers (32: authors').
        widths: hidden widths of the slice network ((96, 96, 96, 64, 64, 32): authors'); the
            output layer (3 channels) is added.
        dilations: 7 dilations, ``PAPER_DILATIONS`` (default) or ``AUTHORS_DILATIONS``.
        ops: ``"fused"`` or ``"reference"``.
        checkpoint: recompute the 3D layers in backward.
        efficient: the same function without the input concatenation: the first convolution
            is split by input channels (:func:`~nassd.models.lean.split_conv.split_conv3d`) over the
            volume's parts, and the coordinate channels contribute through
            :func:`~nassd.models.lean.split_conv.coordinate_conv3d`, never as a (B,3,D,h,w) tensor;
            under checkpointing ``wc0`` and the first pool are one node whose backward runs
            through the planes in chunks (:mod:`~nassd.models.lean.stem`), the other pools
            segments of their own.

    Example:
        >>> head = NormalHead(in_channels=8, ops="reference")
        >>> normal = head(volume, depths, K4, out_factor=4)   # (B,3,4h,4w) unit vectors
    """

    def __init__(self, in_channels: int, channels: int = 32,
                 widths: Sequence[int] = (96, 96, 96, 64, 64, 32),
                 dilations: Sequence[int] = PAPER_DILATIONS, ops: str = "fused",
                 checkpoint: bool = False, efficient: bool = False):
        super().__init__()
        resolve_ops(ops)
        self.in_channels, self.ops, self.checkpoint = in_channels, ops, checkpoint
        self.efficient = efficient
        self.stem_planes = None  # planes per chunk of the lean stem's backward (None: auto)
        self.wc0 = nn.Sequential(convbn_3d(in_channels + 3, channels), nn.ReLU(inplace=True),
                                 convbn_3d(channels, channels), nn.ReLU(inplace=True))
        self.pools = nn.ModuleList(
            nn.Sequential(convbn_3d(channels, channels, (2, 3, 3), (2, 1, 1), (0, 1, 1)),
                          nn.ReLU(inplace=True)) for _ in range(3))
        self.slices = SliceNet(channels, tuple(widths) + (3,), dilations)

    def forward(self, volume: Union[torch.Tensor, Sequence[torch.Tensor]], depths: torch.Tensor,
                K: torch.Tensor, out_factor: int = 1) -> torch.Tensor:
        """Normal map of a cost volume.

        Args:
            volume: (B,C,D,h,w) cost-volume features, C = ``in_channels``, or a sequence of
                (B,C_i,D,h,w) parts whose concatenation along channels is the volume.
            depths: (B,D) depths of its planes (``inf`` allowed).
            K: (B,3,3) intrinsics at the volume's (h, w).
            out_factor: integer upsampling factor of the result (4 for an MVDNet volume).
        Returns:
            (B,3,out_factor*h,out_factor*w) unit normals in reference-camera coordinates (float32,
            float64 for float64 input).
        """
        parts = [volume] if isinstance(volume, torch.Tensor) else list(volume)
        self._check(parts, depths, K)
        B, _, D, h, w = parts[0].shape
        coord_dtype = torch.float64 if K.dtype == torch.float64 else torch.float32

        def first(*vs):
            # Inside the checkpointed segment, so the (C+3)-channel copy is never stored.
            coords = voxel_coordinates(depths, K, h, w, dtype=coord_dtype)
            return self.wc0(torch.cat([coords.to(vs[0].dtype)] + list(vs), 1))

        def first_split(*vs):
            conv, bn = self.wc0[0]
            x = split_conv3d(conv.weight[:, 3:], vs)
            x = coordinate_conv3d(x, conv.weight[:, :3],
                                  *voxel_coordinate_factors(depths, K, h, w, dtype=coord_dtype))
            return self.wc0[1](bn(x))

        ck = self.checkpoint

        def to_slices(*vs):
            if self.efficient:  # not checkpointed here (the lean stem is)
                x = self.wc0[2:](first_split(*vs))
            else:
                x = checkpointed(ck, self.wc0, first, *vs)
            for pool in self.pools:
                x = checkpointed(ck, pool, pool, x)
            return x

        if ck and self.efficient and torch.is_grad_enabled():
            # Only the stem's parts (kept by the aggregation anyway) and the pools' inputs
            # (D/2 planes and less) are kept between forward and backward.
            factors = voxel_coordinate_factors(depths, K, h, w, dtype=coord_dtype)
            x = nnet_stem(self, parts, *factors, compute_dtype(parts[0]), self.stem_planes)
            for pool in self.pools[1:]:
                x = checkpointed(ck, pool, pool, x)
        else:
            x = to_slices(*parts)
        normal = self.slices(x, reduce="normalized_sum", ops=self.ops, checkpoint=ck)
        out_dtype = torch.float64 if parts[0].dtype == torch.float64 else torch.float32
        normal = normal.to(out_dtype)
        if out_factor != 1:
            normal = F.normalize(upsample_to_image(normal, out_factor), dim=1, eps=1e-12)
        return normal

    def _check(self, parts, depths, K) -> None:
        for i, p in enumerate(parts):
            if not isinstance(p, torch.Tensor):
                raise TypeError(f"volume must be a torch.Tensor or a sequence of them, got "
                                f"{type(p).__name__} (part {i})")
            if p.dim() != 5 or p.shape[:1] + p.shape[2:] != parts[0].shape[:1] + parts[0].shape[2:]:
                raise ValueError(f"volume must be (B,C,D,H,W) (parts differing in C only), got "
                                 f"shapes {[tuple(q.shape) for q in parts]}")
        B, _, D = parts[0].shape[:3]
        C = sum(p.shape[1] for p in parts)
        if C != self.in_channels:
            raise ValueError(f"volume must have {self.in_channels} channels, got shape "
                             f"{tuple(parts[0].shape[:1]) + (C,) + tuple(parts[0].shape[2:])}")
        if D < 8:
            raise ValueError(f"volume needs at least 8 planes (three depth halvings), got D={D}")
        if depths.shape != (B, D):
            raise ValueError(f"depths must be (B,D) = {(B, D)}, got shape {tuple(depths.shape)}")
        if K.shape != (B, 3, 3):
            raise ValueError(f"K must be (B,3,3) = {(B, 3, 3)}, got shape {tuple(K.shape)}")
