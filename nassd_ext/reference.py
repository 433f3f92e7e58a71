"""The nassd ops in pure torch: the definitions the kernels are tested and timed against.

Same names and signatures as the kernels' wrappers in :mod:`nassd_ext`. They are written the way
the original code computes them (a sampling grid and ``grid_sample``, a Python loop over slices,
``conv2d`` Sobel filters), so they also serve as the baseline of the benchmarks and as a fallback
(``--ops reference``) where the extension cannot be built. Conventions: DESIGN.md §2.
Half and bfloat16 inputs are computed in float32 and the result is cast back.
"""
from __future__ import annotations

import contextlib
from typing import List, Optional, Sequence

import torch
import torch.nn.functional as F

from . import _checks

__all__ = ["plane_sweep_volume", "slice_net", "normalized_slice_sum", "depth_normal_consistency",
           "soft_argmin_depth"]


def _opmath(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _focal_and_centre(K: torch.Tensor, dtype: torch.dtype):
    K = K.to(dtype)
    return K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]


def _inverse_intrinsics(K: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    # Closed form for K = [[fx,0,cx],[0,fy,cy],[0,0,1]].
    fx, fy, cx, cy = _focal_and_centre(K, dtype)
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([1 / fx, zero, -cx / fx, zero, 1 / fy, -cy / fy, zero, zero, one], 1).view(-1, 3, 3)


def source_coordinates(K_ref, K_src, src_T_ref, depths, height: int, width: int):
    """Where each reference pixel at each hypothesis lands in the source image.

    A reference pixel p = (u, v, 1) at inverse depth w = 1/z is X_ref = K_ref^-1 p / w, and
    w K_src (R X_ref + t) = M p + w m with M = K_src R K_ref^-1, m = K_src t. The plane at
    infinity (w = 0) is the pure rotation M p.

    Returns x, y (B,D,H,W) source pixel coordinates and ``valid`` (B,D,H,W), False for points at
    or behind the source camera and for depths outside (0, inf] (negative ones are behind the
    reference camera: since q = w K_src X_src, q_z > 0 with w < 0 is a point behind both cameras).
    """
    with _no_autocast(depths):
        return _source_coordinates(K_ref, K_src, src_T_ref, depths, height, width)


def _no_autocast(x: torch.Tensor):
    # Camera geometry and the loss stay in float32/float64 under autocast (as the kernels do).
    # Devices without autocast (meta: shape inference) have nothing to turn off.
    if not torch.amp.is_autocast_available(x.device.type):
        return contextlib.nullcontext()
    return torch.autocast(x.device.type, enabled=False)


def _source_coordinates(K_ref, K_src, src_T_ref, depths, height: int, width: int):
    dtype = _opmath(depths.dtype if depths.dtype == torch.float64 else K_ref.dtype)
    B = K_ref.shape[0]
    T = src_T_ref.to(dtype)
    R, t = T[:, :3, :3], T[:, :3, 3:]
    Ks = K_src.to(dtype)
    M = Ks @ R @ _inverse_intrinsics(K_ref, dtype)  # (B,3,3)
    m = (Ks @ t).view(B, 1, 3, 1, 1)
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=depths.device),
                          torch.arange(width, dtype=dtype, device=depths.device), indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)]).view(3, -1)
    w = 1.0 / depths.to(dtype)
    w = w.view(B, -1, 1, 1, 1) if depths.dim() == 2 else w.unsqueeze(2)
    q = (M @ p).view(B, 1, 3, height, width) + w * m  # (B,D,3,H,W)
    z = q[:, :, 2]
    # Depths in (0, inf] only: w >= 0 with a positive sign (1/-inf = -0 is behind the camera too).
    valid = (z > 0) & (w[:, :, 0] >= 0) & ~torch.signbit(w[:, :, 0])
    safe_z = torch.where(valid, z, torch.ones_like(z))
    return q[:, :, 0] / safe_z, q[:, :, 1] / safe_z, valid


def warp_source(src, K_ref, K_src, src_T_ref, depths, height: int, width: int) -> torch.Tensor:
    """src (B,C,Hs,Ws) sampled bilinearly at every reference pixel and hypothesis: (B,C,D,H,W).

    Zero outside the source image and for points at or behind the source camera.
    """
    B, C, Hs, Ws = src.shape
    dtype = _opmath(src.dtype)
    x, y, valid = source_coordinates(K_ref, K_src, src_T_ref, depths, height, width)
    # Invalid points are sent two pixels outside the image, where all four bilinear taps read
    # zero padding; the clamp keeps huge coordinates (points near the camera plane) finite.
    x = torch.where(valid, x, torch.full_like(x, -2.0)).clamp(-2.0, Ws + 1.0)
    y = torch.where(valid, y, torch.full_like(y, -2.0)).clamp(-2.0, Hs + 1.0)
    # Pixel centres at integer coordinates; with align_corners=False, g = (2x + 1) / W - 1.
    grid = torch.stack([(2 * x + 1) / Ws - 1, (2 * y + 1) / Hs - 1], -1).to(dtype)
    D = grid.shape[1]
    warped = F.grid_sample(src.to(dtype), grid.view(B, D * height, width, 2), mode="bilinear",
                           padding_mode="zeros", align_corners=False)
    return warped.view(B, C, D, height, width)


def plane_sweep_volume(ref: torch.Tensor, src: torch.Tensor, K_ref: torch.Tensor,
                       K_src: torch.Tensor, src_T_ref: torch.Tensor, depths: torch.Tensor,
                       mode: str = "concat", groups: int = 1) -> torch.Tensor:
    """Plane-sweep cost volume; see :func:`nassd_ext.plane_sweep_volume` for the arguments."""
    _checks.plane_sweep_volume(ref, src, K_ref, K_src, src_T_ref, depths, mode, groups)
    B, C, H, W = ref.shape
    warped = warp_source(src, K_ref, K_src, src_T_ref, depths, H, W)
    D = warped.shape[2]
    if mode == "warp":
        return warped.to(ref.dtype)
    if mode == "concat":
        return torch.cat([ref.unsqueeze(2).expand(B, C, D, H, W), warped.to(ref.dtype)], 1)
    G = groups
    prod = ref.to(warped.dtype).view(B, G, C // G, 1, H, W) * warped.view(B, G, C // G, D, H, W)
    return prod.mean(2).to(ref.dtype)


def normalized_slice_sum(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``s / max(|s|, eps)`` with ``s = x.sum(1)``; see :func:`nassd_ext.normalized_slice_sum`."""
    _checks.normalized_slice_sum(x, eps)
    return F.normalize(x.to(_opmath(x.dtype)).sum(1), dim=1, eps=eps).to(x.dtype)


def slice_net(volume: torch.Tensor, weights: Sequence[torch.Tensor], dilations: Sequence[int],
              shared: Optional[torch.Tensor] = None, negative_slope: float = 0.1,
              reduce: str = "sum", chunk: Optional[int] = None) -> torch.Tensor:
    """The slice-wise 2D network as a loop over slices; see :func:`nassd_ext.slice_net`.

    ``chunk`` is accepted for the common signature; the loop keeps every slice's activations for
    backward, which is the memory cost the fused op removes.
    """
    _checks.slice_net(volume, weights, dilations, shared, reduce)
    outs: List[torch.Tensor] = []
    for s in range(volume.shape[2]):
        x = volume[:, :, s]
        if shared is not None:
            x = torch.cat([shared, x], 1)
        for w, d in zip(weights, dilations):
            x = F.leaky_relu(F.conv2d(x, w, padding=int(d), dilation=int(d)), negative_slope)
        outs.append(x)
    if reduce == "none":
        return torch.stack(outs, 2)
    if reduce == "normalized_sum":
        return normalized_slice_sum(torch.stack(outs, 1))
    return torch.stack(outs, 0).sum(0)


# Sobel filters of DESIGN §3.3, applied as cross-correlation: row-weighted central differences.
_SOBEL_U = ((-1.0, 0.0, 1.0), (-2.0, 0.0, 2.0), (-1.0, 0.0, 1.0))


def depth_normal_consistency(depth: torch.Tensor, normal: torch.Tensor, K: torch.Tensor,
                             mask: Optional[torch.Tensor] = None, beta: float = 1.0,
                             scale: float = 100.0, eps: float = 1e-3,
                             reduction: str = "mean") -> torch.Tensor:
    """The paper's consistency loss L_c; see :func:`nassd_ext.depth_normal_consistency`."""
    _checks.depth_normal_consistency(depth, normal, K, mask, reduction, beta, scale, eps)
    with _no_autocast(depth):
        return _depth_normal_consistency(depth, normal, K, mask, beta, scale, eps, reduction)


def _depth_normal_consistency(depth, normal, K, mask, beta, scale, eps, reduction):
    B, _, H, W = depth.shape
    dtype = _opmath(depth.dtype)
    Z, n = depth.to(dtype), normal.to(dtype)
    sobel_u = torch.tensor(_SOBEL_U, dtype=dtype, device=depth.device) / 8
    filters = torch.stack([sobel_u, sobel_u.t()]).unsqueeze(1)  # (2,1,3,3)
    grad_sobel = F.conv2d(Z, filters, padding=1)  # estimate 1: (dZ/du, dZ/dv)

    fx, fy, cx, cy = (k.view(B, 1, 1, 1) for k in _focal_and_centre(K, dtype))
    u = torch.arange(W, dtype=dtype, device=depth.device).view(1, 1, 1, W)
    v = torch.arange(H, dtype=dtype, device=depth.device).view(1, 1, H, 1)
    rx, ry = (u - cx) / fx, (v - cy) / fy  # r = ((u-cx)/fx, (v-cy)/fy, 1)
    nx, ny, nz = n[:, 0:1], n[:, 1:2], n[:, 2:3]
    n_dot_r = nx * rx + ny * ry + nz
    n_len = n.norm(dim=1, keepdim=True)
    r_len = torch.sqrt(rx * rx + ry * ry + 1)
    # Edge-on surfaces (|n.r^| < eps |n|) and n = 0 are left out.
    facing = (n_dot_r.abs() >= eps * n_len * r_len) & (n_dot_r != 0)
    safe = torch.where(facing, n_dot_r, torch.ones_like(n_dot_r))
    # Estimate 2, paper eq. 3-4: dZ/du = -n_x Z / (f_x n.r), dZ/dv = -n_y Z / (f_y n.r).
    grad_normal = torch.cat([-nx * Z / (fx * safe), -ny * Z / (fy * safe)], 1)

    inside = torch.ones_like(Z) if mask is None else (mask != 0).to(dtype)
    # A pixel counts when its whole 3x3 neighbourhood is in the image (zero padding) and the mask.
    full = F.conv2d(inside, torch.ones(1, 1, 3, 3, dtype=dtype, device=depth.device), padding=1) > 8.5
    valid = (full & facing).expand(B, 2, H, W)

    diff = scale * (grad_sobel - grad_normal)
    loss = F.smooth_l1_loss(diff, torch.zeros_like(diff), beta=beta, reduction="none")
    loss = torch.where(valid, loss, torch.zeros_like(loss))
    if reduction == "none":
        return loss.to(depth.dtype)
    total = loss.sum()
    if reduction == "sum":
        return total.to(depth.dtype)
    return (total / valid.sum().clamp(min=1)).to(depth.dtype)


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


# The expected inverse depth is clamped at this fraction of the smallest finite plane's.
SOFT_ARGMIN_FLOOR = 1e-2


def plane_probability(cost: torch.Tensor, factor: int) -> torch.Tensor:
    """The (B,D,H,W) softmax over planes of the cost (B,1,D,h,w) upsampled by ``factor``.

    Computed in float32 (float64 for float64 cost), also under autocast.
    """
    with _no_autocast(cost):
        logits = upsample_to_image(cost[:, 0].to(_opmath(cost.dtype)), factor)
        return torch.softmax(logits, 1)


def soft_argmin_depth(cost: torch.Tensor, depths: torch.Tensor, factor: int) -> torch.Tensor:
    """Depth by soft-argmin over inverse depth; see :func:`nassd_ext.soft_argmin_depth`.

    ``1 / max(sum_k p_k / z_k, floor)`` with p = :func:`plane_probability`; the whole (B,D,H,W)
    distribution is materialised (and kept for backward), which the fused op avoids.
    """
    _checks.soft_argmin_depth(cost, depths, factor)
    probability = plane_probability(cost, factor)
    with _no_autocast(cost):
        inv = 1.0 / depths.to(probability.dtype)  # inf -> 0
        finite = torch.where(inv > 0, inv, torch.full_like(inv, float("inf")))
        floor = finite.amin(1) * SOFT_ARGMIN_FLOOR
        expected = (probability * inv.view(*inv.shape, 1, 1)).sum(1, keepdim=True)
        return 1.0 / torch.maximum(expected, floor.view(-1, 1, 1, 1))
