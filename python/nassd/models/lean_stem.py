"""NNet's stem -- ``wc0`` (two conv-BN-ReLU layers) and the first depth-halving layer -- as one
autograd node whose backward works through the depth planes in chunks.

At large resolution NNet's backward sets the training step's peak: under checkpointing the
first layer's backward holds its two input parts, their two gradients, the recomputed
convolution output, BatchNorm's input gradient and the incoming gradient at once, seven volumes
of (B,32,D,h,w). Here the node keeps only its input parts (the aggregation keeps them anyway)
and the BatchNorm statistics. Its backward, given dL/dp for the D/2-plane output p:

1. recomputes ``z1 = relu(BN1(conv1([coords; parts])))`` and ``z2 = relu(BN2(conv2(z1)))`` in
   full, BatchNorm applied in place (two volumes);
2. pool layer: per chunk of output planes ``[a, b)`` (input planes ``[2a, 2b)``, no overlap:
   kernel 2, stride 2 along depth) recomputes the pre-BN output, takes BN-ReLU's gradient and
   writes dL/dz2 over z2's own planes;
3. ``wc0``'s layers: per chunk of planes, recompute the pre-BN output from the inputs' planes
   ``[a-1, b+1)`` and take the gradient of the inputs' halo; each input gradient plane is
   written once complete (two planes later), over the buffer of a volume that no later chunk
   reads: dL/dz1 over z1, the first part's gradient over dL/dz1.

BatchNorm in train mode needs two sums over the whole volume of the incoming gradient before
any input gradient (``sum dL/dy`` and ``sum dL/dy * xhat`` with the ReLU mask applied), so each
layer takes two passes over its chunks: the pre-BN output is recomputed per pass instead of
kept. The backward holds at most its inputs, about two volumes and a chunk's temporaries,
besides the incoming gradient (half a volume).

The function, its gradients and the BatchNorm state are those of the plain layers
(``nn.BatchNorm3d`` train and eval semantics, running statistics updated once by the forward;
tested in float64); the voxel-coordinate channels enter as in
:func:`~nassd.models.split_conv.coordinate_conv3d`, materialised per chunk only.
"""
from __future__ import annotations

from typing import Callable, List, Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from .chunked import ChunkedBN, accumulate, chunk_planes, chunks, halo
from .lean_layers import _batch_norm
from .split_conv import coordinate_conv3d, split_conv3d

_POOL = dict(stride=(2, 1, 1), padding=(0, 1, 1))


def _layer_backward(inputs: Callable[[int, int], List[torch.Tensor]],
                    weights: Sequence[torch.Tensor], grad_out: torch.Tensor, norm: ChunkedBN,
                    into: Sequence[Optional[torch.Tensor]], step: int) -> List[torch.Tensor]:
    """Weight gradients of ``z = relu(BN(sum_i conv3d(x_i, W_i, padding=1)))``, input
    gradients written into ``into``.

    Args:
        inputs: ``inputs(a, b)`` -> the inputs' planes ``[a-1, b+1)`` (:func:`_halo`).
        weights: W_i (Cout, C_i, 3, 3, 3).
        grad_out: (B,Cout,D,h,w) dL/dz.
        into: per input, the (B,C_i,D,h,w) buffer its gradient goes to, or None (not wanted).
            Plane d is written after chunk ``[a, b)`` with ``d < b-1`` is done: it may be
            ``grad_out`` or an input that the chunks read, since no later chunk reads plane d.
    Returns:
        The weights' gradients, float32 (float64 for float64 weights).
    """
    D = grad_out.shape[2]
    spans = chunks(D, step)

    def pre_bn(xs):
        y = None
        for x, w in zip(xs, weights):
            c = F.conv3d(x, w, padding=(0, 1, 1))
            y = c if y is None else y.add_(c)
        return y

    if norm.batch:
        for a, b in spans:
            norm.accumulate(pre_bn(inputs(a, b)), grad_out[:, :, a:b])
    grads: List[Optional[torch.Tensor]] = [None] * len(weights)
    carry: List[Optional[torch.Tensor]] = [None] * len(weights)
    for a, b in spans:
        xs = inputs(a, b)
        gy = norm.grad(pre_bn(xs), grad_out[:, :, a:b])
        for i, (x, w) in enumerate(zip(xs, weights)):
            gx, gw, _ = torch.ops.aten.convolution_backward(
                gy, x, w, bias_sizes=None, stride=[1, 1, 1], padding=[0, 1, 1],
                dilation=[1, 1, 1], transposed=False, output_padding=[0, 0, 0], groups=1,
                output_mask=[into[i] is not None, True, False])
            grads[i] = accumulate(grads[i], gw)
            if into[i] is None:
                continue
            # gx holds planes a-1 .. b; planes a-1 and a have the previous chunk's share too.
            if carry[i] is not None:
                gx[:, :, :2] += carry[i]
            first = 1 if a == 0 else 0
            into[i][:, :, a - 1 + first:b - 1].copy_(gx[:, :, first:b - a])
            carry[i] = gx[:, :, b - a:].clone()
        del xs, gy
    for i, c in enumerate(carry):
        if into[i] is not None:
            into[i][:, :, D - 1].copy_(c[:, :, 0])
    return grads


def _pool_backward(z: torch.Tensor, w: torch.Tensor, grad_out: torch.Tensor,
                   norm: ChunkedBN, step: int) -> torch.Tensor:
    """Weight gradient of ``relu(BN(conv3d(z, w, stride=(2,1,1), padding=(0,1,1))))``;
    dL/dz is written over z (output planes ``[a, b)`` read input planes ``[2a, 2b)`` alone)."""
    Dout = grad_out.shape[2]
    spans = chunks(Dout, step)
    if norm.batch:
        for a, b in spans:
            norm.accumulate(F.conv3d(z[:, :, 2 * a:2 * b], w, **_POOL), grad_out[:, :, a:b])
    grad_w = None
    for a, b in spans:
        zc = z[:, :, 2 * a:2 * b]
        gy = norm.grad(F.conv3d(zc, w, **_POOL), grad_out[:, :, a:b])
        gz, gw, _ = torch.ops.aten.convolution_backward(
            gy, zc, w, bias_sizes=None, stride=[2, 1, 1], padding=[0, 1, 1], dilation=[1, 1, 1],
            transposed=False, output_padding=[0, 0, 0], groups=1,
            output_mask=[True, True, False])
        grad_w = accumulate(grad_w, gw)
        zc.copy_(gz)
    z[:, :, 2 * Dout:].zero_()  # an odd last plane feeds no output
    return grad_w


class _Stem:
    """The layers the node runs, and its chunking (``planes`` None: ``chunk_planes``)."""

    def __init__(self, head: nn.Module, n_parts: int, planes: Optional[int]):
        (self.conv1, self.bn1), _, (self.conv2, self.bn2), _ = head.wc0
        (self.convp, self.bnp), _ = head.pools[0]
        self.n_parts, self.planes = n_parts, planes

    def step(self, x: torch.Tensor) -> int:
        return self.planes or chunk_planes(x)


def _first_layer(w1, parts, rx, ry, wd):
    y = split_conv3d(w1[:, 3:], parts)
    return coordinate_conv3d(y, w1[:, :3], rx, ry, wd)


class _StemFunction(torch.autograd.Function):

    @staticmethod
    def forward(ctx, stem: _Stem, rx, ry, wd, *tensors):
        parts, (w1, g1, b1, w2, g2, b2, wp, gp, bp) = tensors[:stem.n_parts], tensors[stem.n_parts:]
        stats = []
        x = _first_layer(w1, parts, rx, ry, wd)
        for bn, conv_w, gamma, beta, conv in ((stem.bn1, w2, g1, b1, dict(padding=1)),
                                              (stem.bn2, wp, g2, b2, _POOL),
                                              (stem.bnp, None, gp, bp, None)):
            x, mean, invstd = _batch_norm(bn, x, gamma, beta, update=True)
            x.relu_()
            stats += [mean, invstd]
            if conv_w is not None:
                x = F.conv3d(x, conv_w, **conv)
        ctx.stem = stem
        ctx.save_for_backward(rx, ry, wd, *tensors, *stats)
        return x

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_p: torch.Tensor):
        stem = ctx.stem
        n = stem.n_parts
        rx, ry, wd, *rest = ctx.saved_tensors
        parts, rest = rest[:n], rest[n:]
        (w1, g1, b1, w2, g2, b2, wp, gp, bp), (m1, i1, m2, i2, mp, ip) = rest[:9], rest[9:]
        acc = torch.float64 if w1.dtype == torch.float64 else torch.float32
        norm1 = ChunkedBN(stem.bn1, g1, b1, m1, i1, acc)
        norm2 = ChunkedBN(stem.bn2, g2, b2, m2, i2, acc)
        normp = ChunkedBN(stem.bnp, gp, bp, mp, ip, acc)
        step = stem.step(parts[0])

        # 1. The layers' outputs again, BatchNorm in place.
        z1 = norm1.apply_(_first_layer(w1, parts, rx, ry, wd), step)
        z2 = norm2.apply_(F.conv3d(z1, w2, padding=1), step)
        # 2. The pool layer; dL/dz2 replaces z2.
        grad_wp = _pool_backward(z2, wp, grad_p, normp, max(1, step // 2))
        grad_z2 = z2
        del z2
        # 3. wc0's second layer; dL/dz1 replaces z1.
        grad_w2, = _layer_backward(lambda a, b: [halo(z1, a, b)], [w2], grad_z2, norm2,
                                   [z1], step)
        grad_z1 = z1
        del z1, grad_z2
        # wc0's first layer, over [coordinates; parts]; the first part's gradient replaces
        # dL/dz1 where it can (same shape and dtype).
        B, _, D, h, w = parts[0].shape
        xy = torch.stack([rx, ry], 1).to(parts[0].dtype)

        def first_inputs(a, b):
            lo, hi = max(a - 1, 0), min(b + 1, D)
            coords = torch.cat([xy[:, :, None].expand(B, 2, hi - lo, h, w),
                                wd[:, None, lo:hi, None, None].to(xy.dtype)
                                .expand(B, 1, hi - lo, h, w)], 1)
            coords = F.pad(coords, (0, 0, 0, 0, lo - (a - 1), (b + 1) - hi))
            return [coords] + [halo(p, a, b) for p in parts]

        into: List[Optional[torch.Tensor]] = [None]
        for i, p in enumerate(parts):
            if not ctx.needs_input_grad[4 + i]:
                into.append(None)
            elif i == 0 and p.shape == grad_z1.shape and p.dtype == grad_z1.dtype:
                into.append(grad_z1)
            else:
                into.append(torch.empty_like(p, memory_format=torch.contiguous_format))
        c = [0]
        for p in parts:
            c.append(c[-1] + p.shape[1])
        weights = [w1[:, :3]] + [w1[:, 3 + c[i]:3 + c[i + 1]] for i in range(n)]
        grads_w1 = _layer_backward(first_inputs, weights, grad_z1, norm1, into, step)
        grad_w1 = torch.cat(grads_w1, 1).to(w1.dtype)
        bn_grads = []
        for norm, gamma in ((norm1, g1), (norm2, g2), (normp, gp)):
            bn_grads += [norm.sum_gx.to(gamma.dtype), norm.sum_g.to(gamma.dtype)]
        return (None, None, None, None, *into[1:], grad_w1, *bn_grads[:2],
                grad_w2.to(w2.dtype), *bn_grads[2:4], grad_wp.to(wp.dtype), *bn_grads[4:])


def nnet_stem(head: nn.Module, parts: Sequence[torch.Tensor], rx: torch.Tensor, ry: torch.Tensor,
              wd: torch.Tensor, dtype: torch.dtype, planes: Optional[int] = None) -> torch.Tensor:
    """``pools[0](wc0([coords; parts]))`` of a :class:`~nassd.models.nnet.NormalHead`, with the
    backward of the module doc.

    Args:
        head: the NormalHead (its ``wc0`` and ``pools[0]`` are run).
        parts: (B,C_i,D,h,w) volumes whose channel concatenation is NNet's input.
        rx, ry, wd: :func:`~nassd.models.cost_volume.voxel_coordinate_factors` (no gradient).
        dtype: the compute dtype (autocast's, else the parts').
        planes: depth planes per chunk of the backward (None:
            :func:`~nassd.models.chunked.chunk_planes`).
    Returns:
        (B,channels,D//2,h,w) in ``dtype``.
    """
    stem = _Stem(head, len(parts), planes)
    for conv in (stem.conv1, stem.conv2):
        if conv.bias is not None or conv.padding != (1, 1, 1) or conv.stride != (1, 1, 1):
            raise ValueError(f"nnet_stem: wc0 must be 3x3x3 convolutions with padding 1 and no "
                             f"bias, got {conv}")
    if (stem.convp.kernel_size != (2, 3, 3) or stem.convp.stride != (2, 1, 1)
            or stem.convp.padding != (0, 1, 1) or stem.convp.bias is not None):
        raise ValueError(f"nnet_stem: the first pool must be a (2,3,3) convolution with stride "
                         f"(2,1,1), padding (0,1,1) and no bias, got {stem.convp}")
    params = [stem.conv1.weight.to(dtype), stem.bn1.weight, stem.bn1.bias,
              stem.conv2.weight.to(dtype), stem.bn2.weight, stem.bn2.bias,
              stem.convp.weight.to(dtype), stem.bnp.weight, stem.bnp.bias]
    return _StemFunction.apply(stem, rx, ry, wd, *[p.to(dtype) for p in parts], *params)
