"""Fake (meta) kernels and autograd formulas of the nassd ops, registered from Python.

The forward and backward kernels are C++/CUDA dispatcher ops; here plane_sweep_volume and
slice_net are tied to their backward ops (``torch.library.register_autograd``), while
normalized_slice_sum and depth_normal_consistency have their autograd kernels in C++ (no Python in
their backward). Every op gets a fake kernel so that ``torch.compile`` and
``torch.library.opcheck`` can trace it without running it.
"""
from __future__ import annotations

import torch

_ops = torch.ops.nassd


def _one_device(op: str, first: str, tensor: torch.Tensor, **others) -> None:
    """The device check of the C++ kernels, for the fake kernels.

    The dispatcher sends a call with any ``meta`` tensor to the fake kernel, whatever the
    devices of the other tensors, so without this check a call with one meta tensor and the
    rest on the CPU returned uninitialised CPU memory. RuntimeError, as TORCH_CHECK raises.
    """
    for name, other in others.items():
        for i, t in enumerate(other if isinstance(other, (list, tuple)) else [other]):
            if t is not None and t.device != tensor.device:
                label = f"{name}[{i}]" if isinstance(other, (list, tuple)) else name
                raise RuntimeError(f"{op}: {label} is on {t.device} but {first} is on "
                                   f"{tensor.device}")


# --- plane_sweep_volume --------------------------------------------------------------------------
@torch.library.register_fake("nassd::plane_sweep_volume")
def _(ref, src, K_ref, K_src, src_T_ref, depths, mode="concat", groups=1):
    _one_device("plane_sweep_volume", "ref", ref, src=src, K_ref=K_ref, K_src=K_src,
                src_T_ref=src_T_ref, depths=depths)
    B, C, H, W = ref.shape
    channels = {"concat": 2 * C, "warp": C, "correlation": groups}[mode]
    return ref.new_empty((B, channels, depths.shape[1], H, W))


@torch.library.register_fake("nassd::_plane_sweep_volume_backward")
def _(grad, ref, src, K_ref, K_src, src_T_ref, depths, mode, groups):
    _one_device("_plane_sweep_volume_backward", "ref", ref, grad=grad, src=src, K_ref=K_ref,
                K_src=K_src, src_T_ref=src_T_ref, depths=depths)
    return torch.empty_like(ref), torch.empty_like(src)


def _plane_sweep_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs[:6])
    ctx.mode, ctx.groups = inputs[6], inputs[7]


def _plane_sweep_backward(ctx, grad):
    # No gradient to K_ref, K_src, src_T_ref or depths (documented in the schema and wrapper).
    grad_ref, grad_src = _ops._plane_sweep_volume_backward(
        grad.contiguous(), *ctx.saved_tensors, ctx.mode, ctx.groups)
    return grad_ref, grad_src, None, None, None, None, None, None


torch.library.register_autograd("nassd::plane_sweep_volume", _plane_sweep_backward,
                                setup_context=_plane_sweep_setup)


# --- normalized_slice_sum ------------------------------------------------------------------------
@torch.library.register_fake("nassd::normalized_slice_sum")
def _(x, eps=1e-12):
    B, S, C, H, W = x.shape
    return x.new_empty((B, C, H, W))


@torch.library.register_fake("nassd::_normalized_slice_sum_backward")
def _(grad, x, eps):
    _one_device("_normalized_slice_sum_backward", "x", x, grad=grad)
    # The gradient of every slice is the same: one (B,1,C,H,W) tensor expanded over S.
    B, S, C, H, W = x.shape
    return x.new_empty((B, 1, C, H, W)).expand(B, S, C, H, W)


# --- slice_net -----------------------------------------------------------------------------------
@torch.library.register_fake("nassd::slice_net")
def _(volume, weights, dilations, shared, negative_slope, reduce, chunk):
    _one_device("slice_net", "volume", volume, weights=weights, shared=shared)
    B, _, S, H, W = volume.shape
    cout = weights[-1].shape[0]
    if reduce == "none":
        return volume.new_empty((B, cout, S, H, W))
    return volume.new_empty((B, cout, H, W))


@torch.library.register_fake("nassd::_slice_net_backward")
def _(grad, volume, weights, dilations, shared, negative_slope, reduce, chunk):
    _one_device("_slice_net_backward", "volume", volume, grad=grad, weights=weights,
                shared=shared)
    grad_shared = torch.empty_like(shared) if shared is not None else volume.new_empty((0,))
    return torch.empty_like(volume), [torch.empty_like(w) for w in weights], grad_shared


def _slice_net_setup(ctx, inputs, output):
    volume, weights, dilations, shared, negative_slope, reduce, chunk = inputs
    ctx.num_weights = len(weights)
    ctx.has_shared = shared is not None
    ctx.save_for_backward(volume, *weights, *([shared] if shared is not None else []))
    ctx.args = (list(dilations), negative_slope, reduce, chunk)


def _slice_net_backward(ctx, grad):
    saved = ctx.saved_tensors
    volume, weights = saved[0], list(saved[1:1 + ctx.num_weights])
    shared = saved[-1] if ctx.has_shared else None
    dilations, negative_slope, reduce, chunk = ctx.args
    grad_volume, grad_weights, grad_shared = _ops._slice_net_backward(
        grad.contiguous(), volume, weights, dilations, shared, negative_slope, reduce, chunk)
    return (grad_volume, list(grad_weights), None, grad_shared if ctx.has_shared else None,
            None, None, None)


torch.library.register_autograd("nassd::slice_net", _slice_net_backward,
                                setup_context=_slice_net_setup)


# --- depth_normal_consistency --------------------------------------------------------------------
@torch.library.register_fake("nassd::depth_normal_consistency")
def _(depth, normal, K, mask=None, beta=1.0, scale=100.0, eps=1e-3, reduction="mean"):
    _one_device("depth_normal_consistency", "depth", depth, normal=normal, K=K, mask=mask)
    if reduction == "none":
        B, _, H, W = depth.shape
        return depth.new_empty((B, 2, H, W))
    return depth.new_empty(())


@torch.library.register_fake("nassd::_depth_normal_consistency_forward")
def _(depth, normal, K, mask, beta, scale, eps, reduction):
    _one_device("depth_normal_consistency", "depth", depth, normal=normal, K=K, mask=mask)
    if reduction == "none":
        B, _, H, W = depth.shape
        loss = depth.new_empty((B, 2, H, W))
    else:
        loss = depth.new_empty(())
    return loss, depth.new_empty((), dtype=torch.int64)


@torch.library.register_fake("nassd::_depth_normal_consistency_backward")
def _(grad, depth, normal, K, mask, count, beta, scale, eps, reduction):
    _one_device("_depth_normal_consistency_backward", "depth", depth, grad=grad, normal=normal,
                K=K, mask=mask, count=count)
    return torch.empty_like(depth), torch.empty_like(normal)


# --- soft_argmin_depth ---------------------------------------------------------------------------
def _soft_argmin_dtype(cost):
    return torch.float64 if cost.dtype == torch.float64 else torch.float32


@torch.library.register_fake("nassd::soft_argmin_depth")
def _(cost, depths, factor):
    _one_device("soft_argmin_depth", "cost", cost, depths=depths)
    B, _, D, h, w = cost.shape
    return cost.new_empty((B, 1, factor * h, factor * w), dtype=_soft_argmin_dtype(cost))


@torch.library.register_fake("nassd::_soft_argmin_depth_backward")
def _(grad, cost, depths, factor):
    _one_device("_soft_argmin_depth_backward", "cost", cost, grad=grad, depths=depths)
    return torch.empty_like(cost)


def _soft_argmin_setup(ctx, inputs, output):
    # Only the low-resolution cost is kept; backward recomputes the softmax per pixel.
    ctx.save_for_backward(inputs[0], inputs[1])
    ctx.factor = inputs[2]


def _soft_argmin_backward(ctx, grad):
    cost, depths = ctx.saved_tensors
    return (_ops._soft_argmin_depth_backward(grad.contiguous(), cost, depths, ctx.factor),
            None, None)


torch.library.register_autograd("nassd::soft_argmin_depth", _soft_argmin_backward,
                                setup_context=_soft_argmin_setup)
