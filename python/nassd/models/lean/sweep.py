"""DPSNet's first 3D block over the plane sweep (``dres0(plane_sweep_volume(...))``) as one
autograd node whose backward keeps at most three volumes besides its incoming gradient.

Under checkpointing autograd recomputes the segment and keeps, for its backward, the swept
volume, both convolutions' outputs, both BatchNorm outputs and the gradients between them: at
1920x1080 this is where a training step's memory peaks. The node keeps only the 2D features
and the BatchNorm statistics. Its backward sweeps again (with autograd, whose plane-sweep node
keeps only the 2D inputs), recomputes conv1's output ``c1`` and conv2's ``c2`` (from
``relu(BN1(c1))`` chunk by chunk, :mod:`~nassd.models.lean.chunked`), writes BN2-ReLU's gradient over
``c2``, conv2's input gradient over that, BN1-ReLU's over that, and then takes the first
convolution's and the sweep's gradients: alive at once at most the volume, two of its
convolution's size and the incoming gradient.

The efficient formulation (:func:`~nassd.models.lean.split_conv.sweep_conv3d`): in concat mode the
volume is the warped source half alone, the reference half's share a 2D convolution per depth
tap; in correlation mode the volume is the correlation. The function, its gradients and the
BatchNorm state are those of the plain layers (tested in float64).

``sweep_block(..., again=True)`` also gives a function computing the output again from what the
node keeps (no autograd; the forward's BatchNorm statistics; two volumes at once), so that the
residual chain after it need not keep the output for its own backward.
"""
from __future__ import annotations

from types import ModuleType

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from nassd.models.lean.chunked import (CONV_ARGS, ChunkedBN, chunk_planes, chunks, input_grad_,
                                       weight_grad)
from nassd.models.lean.layers import _batch_norm
from nassd.models.lean.split_conv import _depth_taps, sweep_conv3d


class _Sweep:
    """The sweep and dres0's layers the node runs."""

    def __init__(self, block: nn.Sequential, impl: ModuleType, cost_mode: str, groups: int):
        (self.conv1, self.bn1), _, (self.conv2, self.bn2), _ = block
        self.impl, self.concat, self.groups = impl, cost_mode == "concat", groups

    def volume(self, ref, src, K, src_T_ref, depths):
        mode = "warp" if self.concat else "correlation"
        return self.impl.plane_sweep_volume(ref, src, K, K, src_T_ref, depths, mode=mode,
                                            groups=self.groups)

    def first_conv(self, w1, ref, volume):
        if self.concat:
            return sweep_conv3d(w1, ref, volume)
        return F.conv3d(volume, w1, padding=1)


def _reference_share_backward(grad_c1, w_ref, ref, acc):
    """Gradients (ref, w_ref) of the reference half's share of the first convolution.

    The share is ``sum_k taps_k`` at every plane, less tap 0 at plane 0 and tap 2 at plane D-1
    (zero padding along depth), ``taps_k = conv2d(ref, W_ref[:, :, k])``; so
    ``dL/dtaps_k = sum_d dL/dc1[d]`` less ``dL/dc1[0]`` (k = 0) or ``dL/dc1[D-1]`` (k = 2).
    """
    total = grad_c1.sum(2, dtype=acc)
    dtaps = torch.stack([total - grad_c1[:, :, 0].to(acc), total,
                         total - grad_c1[:, :, -1].to(acc)], 1)
    with torch.enable_grad():
        r = ref.detach().requires_grad_(True)
        w = w_ref.detach().requires_grad_(True)
        taps = _depth_taps(w, r)
        return torch.autograd.grad(taps, [r, w], dtaps.to(taps.dtype))


class _SweepBlockFunction(torch.autograd.Function):

    @staticmethod
    def forward(ctx, sweep: _Sweep, K, src_T_ref, depths, ref, src, w1, g1, b1, w2, g2, b2):
        x = sweep.first_conv(w1, ref, sweep.volume(ref, src, K, src_T_ref, depths))
        x, m1, i1 = _batch_norm(sweep.bn1, x, g1, b1, update=True)
        x, m2, i2 = _batch_norm(sweep.bn2, F.conv3d(x.relu_(), w2, padding=1), g2, b2,
                                update=True)
        sweep.inputs = (K, src_T_ref, depths, ref, src, w1, g1, b1, w2, g2, b2, m1, i1, m2, i2)
        ctx.sweep = sweep
        ctx.save_for_backward(K, src_T_ref, depths, ref, src, w1, g1, b1, w2, g2, b2,
                              m1, i1, m2, i2)
        return x.relu_()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        sweep = ctx.sweep
        K, src_T_ref, depths, ref, src, w1, g1, b1, w2, g2, b2, m1, i1, m2, i2 = ctx.saved_tensors
        acc = torch.float64 if w1.dtype == torch.float64 else torch.float32
        norm1 = ChunkedBN(sweep.bn1, g1, b1, m1, i1, acc, relu=True)
        norm2 = ChunkedBN(sweep.bn2, g2, b2, m2, i2, acc, relu=True)
        wants_ref, wants_src = ctx.needs_input_grad[4], ctx.needs_input_grad[5]
        with torch.enable_grad():  # the sweep's own node keeps only the 2D inputs
            ref_in = ref.detach().requires_grad_(wants_ref)
            src_in = src.detach().requires_grad_(wants_src)
            volume = sweep.volume(ref_in, src_in, K, src_T_ref, depths)
        v = volume.detach()
        c1 = sweep.first_conv(w1, ref, v)                                  # volume, c1
        step = chunk_planes(c1)
        c2 = torch.empty_like(c1)                                          # + c2
        for a, b in chunks(c1.shape[2], step):
            c2[:, :, a:b] = F.conv3d(norm1.halo(c1, a, b), w2, padding=(0, 1, 1))
        grad_c2 = norm2.backward_(c2, grad, step, out=c2)
        del c2
        grad_w2 = weight_grad(grad_c2, lambda a, b: norm1.halo(c1, a, b), w2, step)
        grad_c1 = norm1.backward_(c1, input_grad_(grad_c2, w2, step), step)
        del c1, grad_c2                                                    # volume, grad_c1
        c_ref = w1.shape[1] - v.shape[1]
        w_vol = w1[:, c_ref:]
        grad_v, grad_w_vol, _ = torch.ops.aten.convolution_backward(
            grad_c1, v, w_vol, **CONV_ARGS, output_mask=[wants_ref or wants_src, True, False])
        grad_ref = None
        if c_ref:
            grad_ref, grad_w_ref = _reference_share_backward(grad_c1, w1[:, :c_ref], ref, acc)
            grad_w1 = torch.cat([grad_w_ref, grad_w_vol], 1)
        else:
            grad_w1 = grad_w_vol
        del grad_c1, v
        inputs = {name: t for name, t in (("ref", ref_in), ("src", src_in)) if t.requires_grad}
        swept = dict(zip(inputs, torch.autograd.grad(volume, list(inputs.values()), grad_v)
                         if inputs else ()))
        if wants_ref:
            grad_ref = swept["ref"] if grad_ref is None else grad_ref.add_(swept["ref"])
        bn = [norm1.sum_gx.to(g1.dtype), norm1.sum_g.to(b1.dtype), norm2.sum_gx.to(g2.dtype),
              norm2.sum_g.to(b2.dtype)]
        return (None, None, None, None, grad_ref if wants_ref else None, swept.get("src"), grad_w1,
                bn[0], bn[1], grad_w2.to(w2.dtype), bn[2], bn[3])


def _output_again(sweep: _Sweep) -> torch.Tensor:
    """The node's output again, without autograd, BatchNorm with the forward's statistics
    (two volumes at once)."""
    K, src_T_ref, depths, ref, src, w1, g1, b1, w2, g2, b2, m1, i1, m2, i2 = sweep.inputs
    acc = torch.float64 if w1.dtype == torch.float64 else torch.float32
    with torch.no_grad():
        c1 = sweep.first_conv(w1, ref, sweep.volume(ref, src, K, src_T_ref, depths))
        step = chunk_planes(c1)
        z1 = ChunkedBN(sweep.bn1, g1, b1, m1, i1, acc, relu=True).apply_(c1, step)
        c2 = F.conv3d(z1, w2, padding=1)
        del c1, z1
        return ChunkedBN(sweep.bn2, g2, b2, m2, i2, acc, relu=True).apply_(c2, step)


def sweep_block(block: nn.Sequential, impl: ModuleType, cost_mode: str, groups: int,
                ref: torch.Tensor, src: torch.Tensor, K: torch.Tensor, src_T_ref: torch.Tensor,
                depths: torch.Tensor, dtype: torch.dtype, again: bool = False):
    """``dres0`` over the plane sweep (efficient formulation), with the backward of the module
    doc.

    Args:
        block: ``dres0`` = ``[convbn_3d(Cv, C), ReLU, convbn_3d(C, C), ReLU]``.
        impl: the ops' module (:func:`~nassd.models.backend.resolve_ops`).
        cost_mode, groups: as :class:`~nassd.models.cost_volume.CostAggregation`.
        ref, src: (B,C,h,w) features; K (B,3,3) at their resolution; src_T_ref (B,4,4);
            depths (B,D).
        dtype: the compute dtype (autocast's, else the features').
        again: also return a function that computes the output again (no autograd, the
            forward's BatchNorm statistics), for a consumer that would rather recompute it
            than keep it (:func:`~nassd.models.lean.layers.residual_chain`).
    Returns:
        (B,C,D,h,w) in ``dtype`` (with ``again``: and the function).
    """
    sweep = _Sweep(block, impl, cost_mode, groups)
    for conv in (sweep.conv1, sweep.conv2):
        if conv.bias is not None or conv.padding != (1, 1, 1) or conv.stride != (1, 1, 1):
            raise ValueError(f"sweep_block: dres0 must be 3x3x3 convolutions with padding 1 and "
                             f"no bias, got {conv}")
    out = _SweepBlockFunction.apply(
        sweep, K, src_T_ref, depths, ref.to(dtype), src.to(dtype), sweep.conv1.weight.to(dtype),
        sweep.bn1.weight, sweep.bn1.bias, sweep.conv2.weight.to(dtype), sweep.bn2.weight,
        sweep.bn2.bias)
    return (out, lambda: _output_again(sweep)) if again else out
