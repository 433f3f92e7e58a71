"""Typed wrappers of the nassd ops (torch.ops.nassd.*), with argument checks and docstrings.

Conventions (DESIGN.md §2): pixels u = column, v = row, centres at integer coordinates; OpenCV
cameras; ``K = [[fx,0,cx],[0,fy,cy],[0,0,1]]`` at the resolution of the tensor it is used with;
``src_T_ref`` maps reference-camera points to source-camera points.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch

from . import _checks
from ._loader import require

__all__ = ["plane_sweep_volume", "slice_net", "normalized_slice_sum", "depth_normal_consistency",
           "soft_argmin_depth"]

def _autocast_dtype(x: torch.Tensor) -> Optional[torch.dtype]:
    """The autocast dtype active for x's device, or None outside autocast.

    The ops have no autocast kernels of their own, so the wrappers apply autocast's policy:
    feature tensors of the volume ops run in the low-precision dtype (the memory saving), the
    loss and the normalisation in float32. Cameras, poses and depths are never cast down.
    """
    if not isinstance(x, torch.Tensor):
        return None  # the argument checks that follow name it
    device_type = x.device.type
    if device_type not in ("cpu", "cuda") or not torch.is_autocast_enabled(device_type):
        return None
    return torch.get_autocast_dtype(device_type)


def _cast(dtype: Optional[torch.dtype], *tensors):
    if dtype is None:
        return tensors
    return tuple(t.to(dtype) if isinstance(t, torch.Tensor) and t.is_floating_point() else t
                 for t in tensors)


# Working-set budget for slice_net's automatic chunk: slices are folded into the batch until one
# chunk's activations reach about this many bytes.
_SLICE_NET_CHUNK_BYTES = 256 * 2**20


def plane_sweep_volume(ref: torch.Tensor, src: torch.Tensor, K_ref: torch.Tensor,
                       K_src: torch.Tensor, src_T_ref: torch.Tensor, depths: torch.Tensor,
                       mode: str = "concat", groups: int = 1) -> torch.Tensor:
    """Fused plane-sweep warping and cost-volume building.

    Every reference pixel (u, v) and hypothesis depth z is back-projected, moved into the source
    camera and projected; ``src`` is sampled there bilinearly (zero outside the image and for
    points at or behind the source camera). No sampling grid or warped copy is materialised.
    Only depths in (0, inf] sample: a hypothesis at a negative depth (behind the reference
    camera, -inf included), at depth 0 or NaN gives zeros in the warped source (and no gradient),
    with no error.

    Args:
        ref: (B,C,H,W) reference features.
        src: (B,C,Hs,Ws) source features (may differ in size from ``ref``; ``K_src`` is its K).
        K_ref: (B,3,3) intrinsics of ``ref`` at its resolution.
        K_src: (B,3,3) intrinsics of ``src`` at its resolution.
        src_T_ref: (B,4,4) or (B,3,4) pose, ``X_src = R X_ref + t``.
        depths: (B,D) depths of fronto-parallel planes, or (B,D,H,W) per-pixel hypotheses, in
            metres, positive; ``inf`` is the plane at infinity (the kernels use 1/z); a
            depth outside (0, inf] (negative, zero, NaN) gives zeros.
        mode: ``"concat"`` -> (B,2C,D,H,W) = [ref broadcast over D; warped src];
            ``"warp"`` -> (B,C,D,H,W) warped src; ``"correlation"`` -> (B,G,D,H,W), per group of
            C/G channels the mean of ref * warped src.
        groups: G for ``"correlation"``; must divide C.

    Returns:
        The cost volume, in the dtype of ``ref``.

    Gradients flow to ``ref`` and ``src`` only: ``K_ref``, ``K_src``, ``src_T_ref`` and ``depths``
    receive none. K and the pose are checked for finite values when they are CPU tensors (on a
    GPU the check would synchronise every call; a non-finite projection samples zeros there).

    The backward is deterministic (bitwise repeatable) on the CPU, and on CUDA for plane depths
    (B,D); on CUDA with per-pixel depths (B,D,H,W) it adds with atomics, and raises under
    ``torch.use_deterministic_algorithms(True)``.

    Example:
        >>> vol = plane_sweep_volume(f_ref, f_src, K4, K4, T, depths)  # (B,64,D,H,W) for C=32
    """
    ref, src = _cast(_autocast_dtype(ref), ref, src)
    _checks.plane_sweep_volume(ref, src, K_ref, K_src, src_T_ref, depths, mode, groups)
    require()
    return torch.ops.nassd.plane_sweep_volume(ref, src, K_ref, K_src, src_T_ref, depths, mode,
                                              int(groups))


def normalized_slice_sum(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Sum over slices and L2-normalise over channels: ``s / max(|s|, eps)``, ``s = x.sum(1)``.

    Args:
        x: (B,S,C,H,W) per-slice outputs (NNet: C = 3).
        eps: lower bound of the norm (as ``torch.nn.functional.normalize``).

    Returns:
        (B,C,H,W) unit vectors (zero where the sum is zero).
    """
    if _autocast_dtype(x) is not None:
        (x,) = _cast(torch.float32, x)
    _checks.normalized_slice_sum(x, eps)
    require()
    return torch.ops.nassd.normalized_slice_sum(x, float(eps))


def slice_net(volume: torch.Tensor, weights: Sequence[torch.Tensor], dilations: Sequence[int],
              shared: Optional[torch.Tensor] = None, negative_slope: float = 0.1,
              reduce: str = "sum", chunk: Optional[int] = None) -> torch.Tensor:
    """One 2D network applied to every depth slice of a volume, then reduced over slices.

    Each slice ``x_s = volume[:, :, s]`` (with ``shared`` in front, ``cat([shared, x_s], 1)``)
    goes through ``conv3x3(dilation d_i, padding d_i, no bias) -> LeakyReLU`` for every layer, the
    last included. Slices are folded into the batch ``chunk`` at a time; only the inputs are
    saved, and backward recomputes each chunk's activations, so memory does not grow with S.

    Args:
        volume: (B,C,S,H,W).
        weights: list of (Cout_i, Cin_i, 3, 3); ``Cin_0 = Cs + C``.
        dilations: one per layer (NNet: (1,2,4,6,8,1,1)).
        shared: optional (B,Cs,H,W) features put in front of every slice.
        negative_slope: LeakyReLU slope.
        reduce: ``"sum"`` -> (B,Cout,H,W); ``"normalized_sum"`` -> the sum L2-normalised over
            channels (a normal map for Cout = 3); ``"none"`` -> (B,Cout,S,H,W).
        chunk: slices per batch fold; ``None`` picks it from a ~256 MB activation budget.
    """
    low = _autocast_dtype(volume)
    if low is not None:
        volume, shared, *weights = _cast(low, volume, shared, *weights)
    _checks.slice_net(volume, weights, dilations, shared, reduce)
    require()
    if chunk is None:
        B, _, S, H, W = volume.shape
        widest = max(max(int(w.shape[0]), int(w.shape[1])) for w in weights)
        per_slice = B * H * W * widest * volume.element_size() * (len(weights) + 1)
        chunk = max(1, min(S, _SLICE_NET_CHUNK_BYTES // max(per_slice, 1)))
    if int(chunk) < 1:
        raise ValueError(f"chunk must be >= 1 or None, got {chunk}")
    return torch.ops.nassd.slice_net(volume, list(weights), [int(d) for d in dilations], shared,
                                     float(negative_slope), reduce, int(chunk))


def depth_normal_consistency(depth: torch.Tensor, normal: torch.Tensor, K: torch.Tensor,
                             mask: Optional[torch.Tensor] = None, beta: float = 1.0,
                             scale: float = 100.0, eps: float = 1e-3,
                             reduction: str = "mean") -> torch.Tensor:
    """The depth/normal consistency loss L_c of the paper (eq. 3-4).

    Estimate 1 of (dZ/du, dZ/dv) is the Sobel filter ``[[-1,0,1],[-2,0,2],[-1,0,1]]/8`` (and its
    transpose) on ``depth``; estimate 2 follows from the normal and the pinhole model,
    ``dZ/du = -n_x Z / (f_x n.r)``, ``dZ/dv = -n_y Z / (f_y n.r)``,
    ``r = ((u-cx)/fx, (v-cy)/fy, 1)``. The loss is ``smooth_l1(scale * (est1 - est2), beta)`` on
    pixels whose 3x3 neighbourhood is inside the image and ``mask``, leaving out edge-on surfaces
    (``|n.r^| < eps |n|``) and ``n = 0``.

    Args:
        depth: (B,1,H,W) z-depth.
        normal: (B,3,H,W) normals in camera coordinates (need not be unit length).
        K: (B,3,3) intrinsics at this resolution.
        mask: optional (B,1,H,W), nonzero where the pixel may be used.
        beta: smooth-L1 threshold (0 gives L1).
        scale: factor on the difference before the loss.
        eps: edge-on threshold on ``|n.r^| / |n|``.
        reduction: ``"mean"`` over valid (pixel, component) pairs (0 when none), ``"sum"``, or
            ``"none"`` -> (B,2,H,W) with zeros where not valid.

    Gradients flow to ``depth`` and ``normal``; ``K`` and ``mask`` receive none.
    """
    if _autocast_dtype(depth) is not None:
        depth, normal = _cast(torch.float32, depth, normal)
    _checks.depth_normal_consistency(depth, normal, K, mask, reduction, beta, scale, eps)
    require()
    return torch.ops.nassd.depth_normal_consistency(depth, normal, K, mask, float(beta),
                                                    float(scale), float(eps), reduction)


def soft_argmin_depth(cost: torch.Tensor, depths: torch.Tensor, factor: int) -> torch.Tensor:
    """DPSNet's soft-argmin at image resolution, fused: depth = ``1 / max(E[1/z], floor)``.

    The cost of every plane is upsampled bilinearly by ``factor`` (image pixel v reads the cost at
    ``v / factor``, the border repeated: ``nassd_ext.reference.upsample_to_image``), a softmax over
    the planes gives ``p_k`` at every image pixel, and the expected inverse depth
    ``E = sum_k p_k / z_k`` is clamped at 1% of the smallest finite plane's inverse depth (so a
    distribution on the plane at infinity gives a large, finite depth) and inverted.
    No (B,D,H,W) tensor is materialised, in forward or backward: backward recomputes the
    upsampled cost and the softmax per pixel. For the distribution itself (confidence maps,
    pictures) use ``nassd_ext.reference.plane_probability``.

    Args:
        cost: (B,1,D,h,w) matching cost (higher = likelier), any float dtype.
        depths: (B,D) plane depths in metres, positive; ``inf`` is the plane at infinity.
        factor: integer upsampling factor; the output is (factor*h, factor*w).

    Returns:
        (B,1,H,W) depth, float32 (float64 for float64 cost), also under autocast.

    Gradients flow to ``cost``; ``depths`` receives none.

    Example:
        >>> depth = soft_argmin_depth(cost, depths, 4)  # (B,1,4h,4w)
    """
    _checks.soft_argmin_depth(cost, depths, factor)
    require()
    return torch.ops.nassd.soft_argmin_depth(cost, depths, int(factor))
