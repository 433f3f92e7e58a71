"""NNet's stem -- ``wc0`` (two conv-BN-ReLU layers) and the first depth-halving layer -- as one
autograd node that keeps only its inputs.

Under checkpointing the first layer's backward holds its two input parts, their two gradients,
the recomputed convolution output, BatchNorm's input gradient and the incoming gradient at
once: seven volumes of (B,32,D,h,w), where a training step's memory peaked at large
resolution. Here the node keeps its input parts (the aggregation keeps them anyway) and the
BatchNorm statistics. Its backward, given dL/dp for the D/2-plane output p:

1. recomputes the pre-BN outputs ``y1 = conv1([coords; parts])`` and ``y2 = conv2(z1)``,
   ``z1 = relu(BN1(y1))`` formed per chunk of planes with its halo (two volumes);
2. pool layer: per chunk of output planes ``[a, b)`` (input planes ``[2a, 2b)``: kernel 2,
   stride 2 along depth, no overlap) forms ``z2 = relu(BN2(y2))``, recomputes the pool's
   pre-BN output, takes BN-ReLU's gradient (:class:`~nassd.models.lean.chunked.ChunkedBN`, a
   first pass for its sums), then dL/dz2 and BN2-ReLU's gradient, written over y2's chunk; in
   train mode BN2's sums need every chunk's dL/dz2 first, so dL/dz2 is taken twice rather than
   kept;
3. ``wc0``: y2's buffer, now dL/dy2, becomes dL/dz1 (conv2's input gradient, in place; its
   weight gradient from z1 per chunk) and dL/dy1 (BN1-ReLU's), from which the parts' and
   conv1's gradients are taken.

At most two volumes are alive besides the parts and the incoming gradient (half a volume);
at the end one part's gradient, the last C-channel part's being written over dL/dy1. The convolutions run as under
``torch.utils.checkpoint``, but for the pool's: its forward twice more and its input gradient
once more (the two first passes for the BatchNorms' sums). The function, its
gradients and the BatchNorm state are those of the plain layers (``nn.BatchNorm3d`` train and
eval semantics, running statistics updated once by the forward; tested in float64); the
voxel-coordinate channels enter as in :func:`~nassd.models.lean.split_conv.coordinate_conv3d`, and
their weight's gradient is taken over chunks of the coordinates.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from nassd.models.lean.chunked import (CONV_ARGS, ChunkedBN, accumulate, chunk_planes, chunks,
                                       input_grad_, pad_planes, pool_chunk_planes, weight_grad)
from nassd.models.lean.layers import _batch_norm
from nassd.models.lean.split_conv import coordinate_conv3d, split_conv3d

_POOL = dict(stride=(2, 1, 1), padding=(0, 1, 1))


def _pool_backward(y: torch.Tensor, norm_in: ChunkedBN, w: torch.Tensor,
                   grad_out: torch.Tensor, norm: ChunkedBN, step: int) -> torch.Tensor:
    """Weight gradient of ``relu(BN(conv3d(z, w, stride=(2,1,1), padding=(0,1,1))))`` with
    ``z = norm_in(y)`` formed per chunk; dL/dy (through ``norm_in``) is written over y.

    Output planes ``[a, b)`` read input planes ``[2a, 2b)`` alone, so each chunk of y is read
    before it is written. In train mode ``norm_in``'s sums need every chunk's dL/dz first: dL/dz
    is taken twice (the pool convolution and its input gradient once more) rather than kept.
    """
    Dout = grad_out.shape[2]
    spans = chunks(Dout, step)
    if norm.batch:
        for a, b in spans:
            zc = norm_in.forward(y[:, :, 2 * a:2 * b])
            norm.accumulate(F.conv3d(zc, w, **_POOL), grad_out[:, :, a:b])

    def grad_z(a, b, weight: bool):  # dL/dz of input planes [2a, 2b), and dL/dw's share
        zc = norm_in.forward(y[:, :, 2 * a:2 * b])
        gy = norm.grad(F.conv3d(zc, w, **_POOL), grad_out[:, :, a:b], sums=weight)
        gz, gw, _ = torch.ops.aten.convolution_backward(
            gy, zc, w, bias_sizes=None, stride=[2, 1, 1], padding=[0, 1, 1], dilation=[1, 1, 1],
            transposed=False, output_padding=[0, 0, 0], groups=1,
            output_mask=[True, weight, False])
        return gz, gw

    grad_w = None
    tail = y[:, :, 2 * Dout:]  # an odd last plane feeds no output: dL/dz = 0 there
    if norm_in.batch:
        for a, b in spans:
            gz, gw = grad_z(a, b, weight=True)
            grad_w = accumulate(grad_w, gw)
            norm_in.accumulate(y[:, :, 2 * a:2 * b], gz)
        if tail.shape[2]:
            norm_in.accumulate(tail, torch.zeros_like(tail))
    for a, b in spans:
        gz, gw = grad_z(a, b, weight=not norm_in.batch)
        if gw is not None:
            grad_w = accumulate(grad_w, gw)
        y[:, :, 2 * a:2 * b].copy_(norm_in.grad(y[:, :, 2 * a:2 * b], gz))
    if tail.shape[2]:
        tail.copy_(norm_in.grad(tail, torch.zeros_like(tail)))
    return grad_w


class _Stem:
    """The layers the node runs, and its chunking (``planes`` None: ``chunk_planes``)."""

    def __init__(self, head: nn.Module, n_parts: int, planes: Optional[int]):
        (self.conv1, self.bn1), _, (self.conv2, self.bn2), _ = head.wc0
        (self.convp, self.bnp), _ = head.pools[0]
        self.n_parts, self.planes = n_parts, planes

    def step(self, x: torch.Tensor) -> int:
        return self.planes or chunk_planes(x)

    def pool_step(self, y: torch.Tensor, step: int) -> int:
        return max(1, step // 2) if self.planes else pool_chunk_planes(y, step)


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

        # 1. The convolutions' outputs y1, y2 again (pre-BN): y2's input relu(BN1(y1)) per
        #    chunk with its halo.
        y1 = _first_layer(w1, parts, rx, ry, wd)
        y2 = torch.empty_like(y1)
        for a, b in chunks(y1.shape[2], step):
            y2[:, :, a:b] = F.conv3d(norm1.halo(y1, a, b), w2, padding=(0, 1, 1))
        # 2. The pool layer over relu(BN2(y2)) per chunk; dL/dy2 replaces y2.
        grad_wp = _pool_backward(y2, norm2, wp, grad_p, normp, stem.pool_step(y2, step))
        g = y2
        del y2
        # 3. wc0: g becomes dL/dz1 (conv2's input gradient, in place; its weight gradient from
        #    z1 per chunk), then dL/dy1 (BN1-ReLU's).
        grad_w2 = weight_grad(g, lambda a, b: norm1.halo(y1, a, b), w2, step)
        grad_y1 = norm1.backward_(y1, input_grad_(g, w2, step), step)
        del y1, g
        # The coordinate channels' weight, over chunks of the (B,3,D,h,w) coordinates.
        B, _, D, h, w = parts[0].shape
        xy = torch.stack([rx, ry], 1).to(parts[0].dtype)

        def coordinates(a, b):
            lo, hi = max(a - 1, 0), min(b + 1, D)
            coords = torch.cat([xy[:, :, None].expand(B, 2, hi - lo, h, w),
                                wd[:, None, lo:hi, None, None].to(xy.dtype)
                                .expand(B, 1, hi - lo, h, w)], 1)
            return pad_planes(coords, a - 1, b + 1, D)

        grad_w1 = [weight_grad(grad_y1, coordinates, w1[:, :3], step).to(w1.dtype)]
        # The parts' shares of conv1. The last part that wants a gradient and maps C channels to
        # C takes it over dL/dy1's own buffer, once everything else has read it.
        starts = [3 + sum(p.shape[1] for p in parts[:i]) for i in range(n)]
        wants = [ctx.needs_input_grad[4 + i] for i in range(n)]
        over = max((i for i in range(n) if wants[i] and parts[i].shape[1] == w1.shape[0]),
                   default=None)
        grads = []
        for i, part in enumerate(parts):
            grad_part, grad_w, _ = torch.ops.aten.convolution_backward(
                grad_y1, part, w1[:, starts[i]:starts[i] + part.shape[1]], **CONV_ARGS,
                output_mask=[wants[i] and i != over, True, False])
            grads.append(grad_part)
            grad_w1.append(grad_w)
        if over is not None:
            w_over = w1[:, starts[over]:starts[over] + parts[over].shape[1]]
            grads[over] = input_grad_(grad_y1, w_over, step)
        grad_w1 = torch.cat(grad_w1, 1)
        bn_grads = []
        for norm, gamma in ((norm1, g1), (norm2, g2), (normp, gp)):
            bn_grads += [norm.sum_gx.to(gamma.dtype), norm.sum_g.to(gamma.dtype)]
        return (None, None, None, None, *grads, grad_w1, *bn_grads[:2],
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
            :func:`~nassd.models.lean.chunked.chunk_planes`).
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
