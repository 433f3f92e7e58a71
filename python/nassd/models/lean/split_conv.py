"""First 3D convolutions of the aggregation and of NNet, computed without their input volumes.

A convolution is linear in its input channels, so ``conv3d(cat([a; b]), W) = conv3d(a, W_a) +
conv3d(b, W_b)``. Channels that are constant along an axis need not be convolved as volumes at
all; what zero padding leaves of them at the volume's faces is added back plane by plane. These
helpers give the same function as the convolution of the concatenated volume (equal to rounding,
tested in float64), while the concatenation, its (B,3,D,h,w) coordinate channels or the
reference half of a plane-sweep volume never exist.

The convolutions here are 3x3x3 with padding 1 and stride 1 (DPSNet's ``convbn_3d``).
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch
import torch.nn.functional as F

from nassd.models.lean.chunked import chunk_planes, chunks


def _opmath(dtype: torch.dtype) -> torch.dtype:
    """The dtype the 2D shares are formed in: float32 for bf16/fp16 volumes."""
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def _depth_taps(weight: torch.Tensor, planes: torch.Tensor, dtype=None) -> torch.Tensor:
    """conv2d of (B,C,h,w) ``planes`` with each depth tap of ``weight`` (Cout,C,3,3,3), in
    ``dtype`` (default planes').

    Returns (B,3,Cout,h,w): tap kd of the kernel applied to the same 2D map.
    """
    dtype = dtype or planes.dtype
    cout, c = weight.shape[:2]
    taps = weight.permute(2, 0, 1, 3, 4).reshape(3 * cout, c, 3, 3)
    out = F.conv2d(planes.to(dtype), taps.to(dtype), padding=1)
    return out.view(out.shape[0], 3, cout, *out.shape[-2:])


def _add_along_depth(out: torch.Tensor, taps: torch.Tensor,
                     per_plane: Optional[Callable[[int, int], torch.Tensor]] = None
                     ) -> torch.Tensor:
    """out (B,Cout,D,h,w) += (in place) the 3x3x3 convolution of a volume constant along depth,
    plus ``per_plane(a, b)`` ((B,Cout,b-a,h,w), planes ``[a, b)``) where given.

    A volume whose every plane is the same 2D map contributes ``sum_kd taps[kd]`` to a plane
    with both neighbours, and the zero padding along D drops tap 0 at plane 0 and tap 2 at
    plane D-1 (both for D = 1). ``taps`` (B,3,Cout,h,w) from :func:`_depth_taps`. The share is
    formed in taps' dtype, a chunk of planes at a time, and rounded into out once.
    """
    # In place: no convolution's backward reads its output, so no volume is copied.
    D = out.shape[2]
    total = taps.sum(1).unsqueeze(2)
    for a, b in chunks(D, chunk_planes(out)):
        term = (total.repeat(1, 1, b - a, 1, 1) if per_plane is None
                else total + per_plane(a, b))
        if a == 0:
            term[:, :, 0] -= taps[:, 0]
        if b == D:
            term[:, :, -1] -= taps[:, 2]
        out[:, :, a:b] += term
    return out


def sweep_conv3d(weight: torch.Tensor, ref: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """``conv3d(cat([ref broadcast over D; warped]), weight, padding=1)`` without the concat.

    The reference half of DPSNet's concat volume is the same for every plane, so its share is
    three 2D convolutions of the reference features (one per depth tap); only the warped source
    half (``plane_sweep_volume(mode="warp")``) is convolved as a volume.

    Args:
        weight: (Cout, 2C, 3, 3, 3), input channels ordered [reference; source].
        ref: (B,C,h,w) reference features.
        warped: (B,C,D,h,w) source features warped onto the planes.
    """
    c = ref.shape[1]
    out = F.conv3d(warped, weight[:, c:].to(warped.dtype), padding=1)
    return _add_along_depth(out, _depth_taps(weight[:, :c], ref, _opmath(out.dtype)))


def coordinate_conv3d(out: torch.Tensor, weight: torch.Tensor, rx: torch.Tensor,
                      ry: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """out += (in place) ``conv3d(voxel coordinates, weight, padding=1)`` without the (B,3,D,h,w) volume.

    The coordinates (:func:`~nassd.models.cost_volume.voxel_coordinates`) are
    ``(r_x(u), r_y(v), w(d))``: the first two are constant along depth (one 2D map each), the
    third is constant over the image, so its share at plane d is
    ``sum_kd w(d + kd - 1) M_kd(v, u)``, ``M_kd`` the tap's 3x3 kernel summed over the pixels
    inside the image (a 2D convolution of ones), ``w`` zero outside ``0..D-1``.

    Args:
        out: (B,Cout,D,h,w) the rest of the convolution.
        weight: (Cout, 3, 3, 3, 3), the coordinate channels' kernel.
        rx, ry: (B,h,w) the per-pixel coordinates; w: (B,D) the per-plane one.
    """
    dtype = _opmath(out.dtype)  # both shares formed in float32 for a bf16 volume
    xy = torch.stack([rx, ry], 1)
    ones = torch.ones(1, 1, *rx.shape[-2:], dtype=dtype, device=out.device)
    inside = _depth_taps(weight[:, 2:3], ones, dtype)[0]        # (3,Cout,h,w): M_kd
    shifted = F.pad(w.to(dtype), (1, 1)).unfold(1, 3, 1)        # (B,D,3): w(d + kd - 1)

    def w_share(a, b):  # planes [a, b) of sum_kd w(d + kd - 1) M_kd
        return torch.einsum("bdk,kchw->bcdhw", shifted[:, a:b], inside)

    return _add_along_depth(out, _depth_taps(weight[:, :2], xy, dtype), w_share)


def split_conv3d(weight: torch.Tensor, parts: Sequence[torch.Tensor]) -> torch.Tensor:
    """``conv3d(cat(parts, 1), weight, padding=1)`` with the weight split by input channels."""
    out, c0 = None, 0
    for part in parts:
        c1 = c0 + part.shape[1]
        y = F.conv3d(part, weight[:, c0:c1].to(part.dtype), padding=1)
        out = y if out is None else out.add_(y)
        c0 = c1
    if c0 != weight.shape[1]:
        raise ValueError(f"the parts have {c0} channels but the weight takes {weight.shape[1]}")
    return out
