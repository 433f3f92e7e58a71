"""DPSNet's residual 3D blocks and cost head with backwards that free every volume when used.

Under checkpointing autograd keeps, for a layer group's backward, every tensor its ops save at
once. These groups do their own backward instead, in an order that drops each volume of the
group's size as soon as it has been used, and recompute rather than keep what is cheap: the
ReLU's output is taken again from the kept convolution output, plane chunk by plane chunk
(:mod:`~nassd.models.lean.chunked`), and BatchNorm's backward and the input gradients of C -> C
convolutions are written over the gradient they come from. The price is arithmetic: block i's
input is recomputed from the chain's input, so four blocks run six block forwards more than
under ``torch.utils.checkpoint`` with one segment per block (which keeps every block's input);
the cost head's second convolution's input gradient is taken twice in train mode (one channel).

- :func:`residual_chain`: ``dres1..dres4``, ``y_i = y_{i-1} + BN2(conv2(r_i))`` with
  ``r_i = relu(BN1(conv1(y_{i-1})))``. Only the chain's input ``y_0`` is kept for backward (and
  two per-channel statistics per block), or not even that: given ``input_again``, each block's
  backward computes ``y_0`` again (dres0 over the sweep, ``sweep_block(..., again=True)``),
  which takes one volume off the chain's backward for four more dres0 forwards.
  Block i's backward recomputes its input from ``y_0`` (blocks 1..i-1, nothing stored,
  BatchNorm with the forward's statistics) and keeps at most two working volumes besides its
  input, ``y_0`` and the gradient from above: conv1's output and
  conv2's (then its gradients, over its buffer), then conv1's input gradient. Autograd over
  nested checkpoint segments (one per block, each holding ``y_0``) keeps four there: both
  convolutions' outputs, the ReLU's output and BN2's output, with the block's recomputed output.
- :func:`cost_head`: ``classify``, ``conv2(relu(BN(conv1(x))))`` down to one channel; its
  backward keeps two working volumes (conv1's output, then its gradient over it; the input
  gradient) where autograd keeps four.

BatchNorm uses whole-batch statistics in train mode exactly as ``nn.BatchNorm3d`` (the running
statistics are updated once, by the forward) and the running statistics in eval mode, so the
functions, their gradients and the module state are those of the plain layers (tested in
float64). All convolutions are 3x3x3 with padding 1 and no bias (DPSNet's ``convbn_3d``).
"""
from __future__ import annotations

from typing import Callable, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from nassd.models.lean.chunked import (CONV_ARGS, ChunkedBN, chunk_planes, chunks, halo,
                                       input_grad_, uses_batch_stats, weight_grad)

# Each block's tensors as inputs of the Function, in this order: conv1 weight, BN1 weight and
# bias, conv2 weight, BN2 weight and bias.
_PER_BLOCK = 6


def _layers(block: nn.Sequential) -> Tuple[nn.BatchNorm3d, nn.BatchNorm3d]:
    """BN1 and BN2 of a block ``[convbn(C, C), ReLU, convbn(C, C)]``."""
    (_, bn1), _, (_, bn2) = block
    return bn1, bn2


def block_parameters(block: nn.Sequential, dtype: torch.dtype) -> List[torch.Tensor]:
    """The block's parameters as the Function takes them: conv weights in the compute dtype
    (autocast's cast, done here so that autograd casts their gradients back), BN's as they are."""
    (conv1, bn1), _, (conv2, bn2) = block
    return [conv1.weight.to(dtype), bn1.weight, bn1.bias,
            conv2.weight.to(dtype), bn2.weight, bn2.bias]


def _batch_norm(bn: nn.BatchNorm3d, x: torch.Tensor, weight, bias, update: bool = False):
    """``bn(x)`` as (output, mean, invstd); running statistics updated only when ``update``."""
    batch_stats = uses_batch_stats(bn)
    momentum, running_mean, running_var = 0.0, None, None
    if not batch_stats or (update and bn.track_running_stats):
        running_mean, running_var = bn.running_mean, bn.running_var
    if update and bn.training and bn.track_running_stats:
        bn.num_batches_tracked.add_(1)
        momentum = (bn.momentum if bn.momentum is not None
                    else 1.0 / float(bn.num_batches_tracked))
    return torch.ops.aten.native_batch_norm(x, weight, bias, running_mean, running_var,
                                            batch_stats, momentum, bn.eps)


def _block_forward(block, x, params, update=False):
    """(y, [BN1's mean and invstd, BN2's]) of one block."""
    bn1, bn2 = _layers(block)
    w1, g1, b1, w2, g2, b2 = params
    r1, mean1, invstd1 = _batch_norm(bn1, F.conv3d(x, w1, padding=1), g1, b1, update)
    out, mean2, invstd2 = _batch_norm(bn2, F.conv3d(r1.relu_(), w2, padding=1), g2, b2, update)
    return out.add_(x), [mean1, invstd1, mean2, invstd2]


def _norms(block, params, stats, dtype):
    """The block's two BatchNorms as :class:`~nassd.models.lean.chunked.ChunkedBN` (BN1 with the
    ReLU after it), with the statistics of the forward."""
    bn1, bn2 = _layers(block)
    w1, g1, b1, w2, g2, b2 = params
    acc = torch.float64 if dtype == torch.float64 else torch.float32
    return (ChunkedBN(bn1, g1, b1, stats[0], stats[1], acc, relu=True),
            ChunkedBN(bn2, g2, b2, stats[2], stats[3], acc, relu=False))


def _block_recompute(block, x, params, stats):
    """The block's output again from its input, BatchNorm in place (x and two volumes)."""
    w1, _, _, w2, _, _ = params
    norm1, norm2 = _norms(block, params, stats, x.dtype)
    step = chunk_planes(x)
    r1 = norm1.apply_(F.conv3d(x, w1, padding=1), step)
    c2 = F.conv3d(r1, w2, padding=1)
    del r1
    return norm2.apply_(c2, step).add_(x)


def _block_backward(block, x, params, stats, grad_y):
    """dL/dx and the gradients of ``params`` of one block, from its input and dL/dy.

    The comments list the block's volumes alive besides x and grad_y (and the chain's y_0).
    """
    w1, g1, b1, w2, g2, b2 = params
    norm1, norm2 = _norms(block, params, stats, x.dtype)
    step = chunk_planes(x)
    c1 = F.conv3d(x, w1, padding=1)                                    # c1
    c2 = torch.empty_like(c1)                                          # c1, c2
    for a, b in chunks(c1.shape[2], step):  # conv2 of relu(BN1(c1)), its input per chunk
        c2[:, :, a:b] = F.conv3d(norm1.halo(c1, a, b), w2, padding=(0, 1, 1))
    grad_c2 = norm2.backward_(c2, grad_y, step, out=c2)              # over c2's buffer
    del c2
    grad_w2 = weight_grad(grad_c2, lambda a, b: norm1.halo(c1, a, b), w2, step)
    grad_c1 = norm1.backward_(c1, input_grad_(grad_c2, w2, step), step)
    del c1, grad_c2                                                    # grad_c1
    grad_x, grad_w1, _ = torch.ops.aten.convolution_backward(
        grad_c1, x, w1, **CONV_ARGS, output_mask=[True, True, False])  # grad_c1, grad_x
    grads = [grad_w1, norm1.sum_gx, norm1.sum_g, grad_w2.to(w2.dtype), norm2.sum_gx,
             norm2.sum_g]
    return grad_x.add_(grad_y), [t.to(p.dtype) for t, p in zip(grads, params)]


class _Chain:
    """What every block's node shares: the blocks and their parameters as the nodes take them."""

    def __init__(self, blocks: Sequence[nn.Sequential], params: Sequence[torch.Tensor],
                 input_again: Optional[Callable[[], torch.Tensor]] = None):
        self.blocks = tuple(blocks)
        self.input_again = input_again  # y_0 recomputed (None: each node keeps y_0)
        self.params = [params[_PER_BLOCK * i:_PER_BLOCK * (i + 1)] for i in range(len(blocks))]
        self.stats: List[List[torch.Tensor]] = [[] for _ in blocks]  # the forward's BN statistics


class _ResidualBlock(torch.autograd.Function):
    """Block i of a chain as one autograd node that keeps the chain's input y_0, not its own.

    One node per block, not one for the chain: the engine holds a node's incoming gradient
    until the node returns, so a single node would hold dL/dy_n through every block's backward.
    """

    @staticmethod
    def forward(ctx, chain: _Chain, i: int, y0: torch.Tensor, x: torch.Tensor, *params):
        y, chain.stats[i] = _block_forward(chain.blocks[i], x, params, update=True)
        ctx.chain, ctx.i = chain, i
        ctx.save_for_backward(*([] if chain.input_again else [y0]), *params)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y: torch.Tensor):
        chain, i = ctx.chain, ctx.i
        saved = list(ctx.saved_tensors)
        x = chain.input_again() if chain.input_again else saved.pop(0)
        params = saved
        for j in range(i):  # the block's input, recomputed from y0
            x = _block_recompute(chain.blocks[j], x, chain.params[j], chain.stats[j])
        grad_x, grads = _block_backward(chain.blocks[i], x, params, chain.stats[i], grad_y)
        return (None, None, None, grad_x, *grads)


def residual_chain(blocks: Sequence[nn.Sequential], y0: torch.Tensor, dtype: torch.dtype,
                   input_again: Optional[Callable[[], torch.Tensor]] = None) -> torch.Tensor:
    """``y = y + block(y)`` for each block, with the backward of the module doc.

    Args:
        blocks: DPSNet residual blocks ``[convbn_3d(C, C), ReLU, convbn_3d(C, C)]``.
        y0: (B,C,D,h,w) the chain's input.
        dtype: the compute dtype (autocast's, else y0's).
        input_again: computes y0 again (no autograd) for each block's backward, so that the
            chain keeps nothing of the volume's size; None: y0 is kept.
    """
    channels = y0.shape[1]
    for i, block in enumerate(blocks):
        (conv1, _), _, (conv2, _) = block
        for conv in (conv1, conv2):
            if (tuple(conv.weight.shape) != (channels, channels, 3, 3, 3) or conv.bias is not None
                    or conv.stride != (1, 1, 1) or conv.padding != (1, 1, 1)):
                raise ValueError(f"residual_chain: block {i} must be 3x3x3 convolutions from "
                                 f"{channels} to {channels} channels (padding 1, no bias), got "
                                 f"{conv}")
    params = [p for block in blocks for p in block_parameters(block, dtype)]
    chain = _Chain(blocks, params, input_again)
    y0 = y0.to(dtype)
    y = y0
    for i in range(len(blocks)):
        y = _ResidualBlock.apply(chain, i, y0, y, *chain.params[i])
    return y


def _head_parts(head: nn.Sequential):
    (conv1, bn), _, conv2 = head
    return conv1, bn, conv2


class _CostHead(torch.autograd.Function):
    """``conv2(relu(BN(conv1(x))))`` keeping x alone for backward."""

    @staticmethod
    def forward(ctx, head: nn.Sequential, x: torch.Tensor, w1, g, b, w2):
        _, bn, _ = _head_parts(head)
        r, mean, invstd = _batch_norm(bn, F.conv3d(x, w1, padding=1), g, b, update=True)
        ctx.head = head
        ctx.save_for_backward(x, w1, g, b, w2, mean, invstd)
        return F.conv3d(r.relu_(), w2, padding=1)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        # The comments list the volumes of x's size alive besides x (grad_out has 1 channel).
        x, w1, gamma, beta, w2, mean, invstd = ctx.saved_tensors
        _, bn, _ = _head_parts(ctx.head)
        acc = torch.float64 if x.dtype == torch.float64 else torch.float32
        norm = ChunkedBN(bn, gamma, beta, mean, invstd, acc, relu=True)
        step = chunk_planes(x)
        c = F.conv3d(x, w1, padding=1)                                     # c
        grad_w2 = weight_grad(grad_out, lambda a, b: norm.halo(c, a, b), w2, step)

        # dL/d relu(BN(c)) = conv_transpose3d(dL/dout, w2) from one channel to C, taken as the
        # forward convolution it equals (w2's channels swapped, its taps flipped; depth padding
        # k - 1 - 2 = 0 over the halo): a transposed convolution with one input channel takes
        # no fast path on the CPU (oneDNN's size rule), and its im2col buffer there is C*27
        # times the chunk, where the forward convolution's is 27 times the one-channel chunk.
        w2_flipped = w2.transpose(0, 1).flip(2, 3, 4)

        def grad_r(a, b):  # dL/d relu(BN(c)) of planes [a, b), from grad_out's [a-1, b+1)
            return F.conv3d(halo(grad_out, a, b), w2_flipped, padding=(0, 1, 1))

        spans = chunks(c.shape[2], step)
        if norm.batch:
            for a, b in spans:
                norm.accumulate(c[:, :, a:b], grad_r(a, b))
        for a, b in spans:  # dL/dc over c
            c[:, :, a:b].copy_(norm.grad(c[:, :, a:b], grad_r(a, b)))
        grad_x, grad_w1, _ = torch.ops.aten.convolution_backward(
            c, x, w1, **CONV_ARGS, output_mask=[True, True, False])       # dL/dc, grad_x
        return (None, grad_x, grad_w1, norm.sum_gx.to(gamma.dtype), norm.sum_g.to(beta.dtype),
                grad_w2.to(w2.dtype))


def cost_head(head: nn.Sequential, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """DPSNet's ``classify`` = ``[convbn_3d(C, C), ReLU, Conv3d(C, 1)]`` on x, with the backward
    of the module doc. Returns (B,1,D,h,w) in ``dtype``."""
    (conv1, bn), _, conv2 = head
    return _CostHead.apply(head, x.to(dtype), conv1.weight.to(dtype), bn.weight,
                           bn.bias, conv2.weight.to(dtype))
