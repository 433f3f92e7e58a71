"""DPSNet's residual 3D blocks and cost head with backwards that free every volume when used.

Under checkpointing autograd keeps, for a layer group's backward, every tensor its ops save at
once. These groups do their own backward instead, in an order that drops each volume of the
group's size as soon as it has been used, and recompute rather than keep what is cheap: the
ReLU's mask is taken again from BatchNorm of the kept convolution output (an elementwise pass).
The convolutions run as often as under ``torch.utils.checkpoint``.

- :func:`residual_chain`: ``dres1..dres4``, ``y_i = y_{i-1} + BN2(conv2(r_i))`` with
  ``r_i = relu(BN1(conv1(y_{i-1})))``. Only the chain's input ``y_0`` is kept for backward (and
  two per-channel statistics per block); block i's backward recomputes its input from ``y_0``
  (blocks 1..i-1, nothing stored) and keeps at most three working volumes besides its input,
  ``y_0`` and the gradient from above. Autograd over nested checkpoint segments (one per block,
  each holding ``y_0``) keeps four there: both convolutions' outputs, the ReLU's output and
  BN2's output, with the block's recomputed output.
- :func:`cost_head`: ``classify``, ``conv2(relu(BN(conv1(x))))`` down to one channel; its
  backward keeps three working volumes where autograd keeps four.

BatchNorm uses whole-batch statistics in train mode exactly as ``nn.BatchNorm3d`` (the running
statistics are updated once, by the forward) and the running statistics in eval mode, so the
functions, their gradients and the module state are those of the plain layers (tested in
float64). All convolutions are 3x3x3 with padding 1 and no bias (DPSNet's ``convbn_3d``).
"""
from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

_CONV_ARGS = dict(bias_sizes=None, stride=[1, 1, 1], padding=[1, 1, 1], dilation=[1, 1, 1],
                  transposed=False, output_padding=[0, 0, 0], groups=1)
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


def _uses_batch_stats(bn: nn.BatchNorm3d) -> bool:
    return bn.training or (bn.running_mean is None and bn.running_var is None)


def _batch_norm(bn: nn.BatchNorm3d, x: torch.Tensor, weight, bias, update: bool = False):
    """``bn(x)`` as (output, mean, invstd); running statistics updated only when ``update``."""
    batch_stats = _uses_batch_stats(bn)
    momentum, running_mean, running_var = 0.0, None, None
    if not batch_stats or (update and bn.track_running_stats):
        running_mean, running_var = bn.running_mean, bn.running_var
    if update and bn.training and bn.track_running_stats:
        bn.num_batches_tracked.add_(1)
        momentum = (bn.momentum if bn.momentum is not None
                    else 1.0 / float(bn.num_batches_tracked))
    return torch.ops.aten.native_batch_norm(x, weight, bias, running_mean, running_var,
                                            batch_stats, momentum, bn.eps)


def _batch_norm_backward(bn: nn.BatchNorm3d, grad, x, weight, mean, invstd):
    """(dL/dx, dL/dweight, dL/dbias) of ``bn`` at x with the statistics of its forward."""
    batch_stats = _uses_batch_stats(bn)
    return torch.ops.aten.native_batch_norm_backward(
        grad, x, weight, None if batch_stats else bn.running_mean,
        None if batch_stats else bn.running_var, mean, invstd, batch_stats, bn.eps,
        [True, True, True])


def _bn_relu_mask(bn, c, weight, bias):
    """1 where ``relu(bn(c))`` passes its gradient, else 0 (one new volume, c's dtype)."""
    return _batch_norm(bn, c, weight, bias)[0].clamp_(min=0).sign_()


def _conv_bn_relu_backward(bn, x, weight, bn_weight, bn_bias, mean, invstd, held):
    """(dL/dx, dL/dweight, dL/dbn_weight, dL/dbn_bias) of ``relu(bn(conv3d(x, weight)))``.

    ``held`` = [conv output, dL/d(ReLU output)], handed over: the caller keeps no reference,
    so each volume is freed here as soon as it has been used (volumes alive besides x: the two,
    plus the ReLU mask, then BN's input gradient alone).
    """
    c, grad_r = held.pop(0), held.pop(0)
    grad_r.mul_(_bn_relu_mask(bn, c, bn_weight, bn_bias))
    grad_c, grad_g, grad_b = _batch_norm_backward(bn, grad_r, c, bn_weight, mean, invstd)
    del c, grad_r
    grad_x, grad_w, _ = torch.ops.aten.convolution_backward(
        grad_c, x, weight, **_CONV_ARGS, output_mask=[True, True, False])
    return grad_x, grad_w, grad_g, grad_b


def _block_forward(block, x, params, update=False):
    """(y, BN2's mean and invstd) of one block."""
    bn1, bn2 = _layers(block)
    w1, g1, b1, w2, g2, b2 = params
    r1 = _batch_norm(bn1, F.conv3d(x, w1, padding=1), g1, b1, update)[0].relu_()
    out, mean2, invstd2 = _batch_norm(bn2, F.conv3d(r1, w2, padding=1), g2, b2, update)
    return out.add_(x), mean2, invstd2


def _block_backward(block, x, params, mean2, invstd2, grad_y):
    """dL/dx and the gradients of ``params`` of one block, from its input and dL/dy.

    The comments count the block's volumes alive besides x and grad_y (and the chain's y_0).
    """
    bn1, bn2 = _layers(block)
    w1, g1, b1, w2, g2, b2 = params
    conv_backward = torch.ops.aten.convolution_backward
    c1 = F.conv3d(x, w1, padding=1)
    r1, mean1, invstd1 = _batch_norm(bn1, c1, g1, b1)
    c2 = F.conv3d(r1.relu_(), w2, padding=1)
    del r1                                                             # c1, c2
    grad_c2, grad_g2, grad_b2 = _batch_norm_backward(bn2, grad_y, c2, g2, mean2, invstd2)
    del c2                                                             # c1, grad_c2
    r1 = _batch_norm(bn1, c1, g1, b1)[0].relu_()                       # + r1
    grad_w2 = conv_backward(grad_c2, r1, w2, **_CONV_ARGS, output_mask=[False, True, False])[1]
    del r1
    # The input gradient reads only the input's shape, which is x's (C -> C blocks, checked by
    # residual_chain), so r1 is freed first.
    grad_r1 = conv_backward(grad_c2, x, w2, **_CONV_ARGS,
                            output_mask=[True, False, False])[0]       # c1, grad_c2, grad_r1
    del grad_c2
    held = [c1, grad_r1]
    del c1, grad_r1
    grad_x, grad_w1, grad_g1, grad_b1 = _conv_bn_relu_backward(bn1, x, w1, g1, b1, mean1,
                                                               invstd1, held)
    return grad_x.add_(grad_y), [grad_w1, grad_g1, grad_b1, grad_w2, grad_g2, grad_b2]


class _Chain:
    """What every block's node shares: the blocks and their parameters as the nodes take them."""

    def __init__(self, blocks: Sequence[nn.Sequential], params: Sequence[torch.Tensor]):
        self.blocks = tuple(blocks)
        self.params = [params[_PER_BLOCK * i:_PER_BLOCK * (i + 1)] for i in range(len(blocks))]


class _ResidualBlock(torch.autograd.Function):
    """Block i of a chain as one autograd node that keeps the chain's input y_0, not its own.

    One node per block, not one for the chain: the engine holds a node's incoming gradient
    until the node returns, so a single node would hold dL/dy_n through every block's backward.
    """

    @staticmethod
    def forward(ctx, chain: _Chain, i: int, y0: torch.Tensor, x: torch.Tensor, *params):
        y, mean2, invstd2 = _block_forward(chain.blocks[i], x, params, update=True)
        ctx.chain, ctx.i = chain, i
        ctx.save_for_backward(y0, *params, mean2, invstd2)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y: torch.Tensor):
        chain, i = ctx.chain, ctx.i
        y0, *params, mean2, invstd2 = ctx.saved_tensors
        x = y0
        for j in range(i):  # the block's input, recomputed from y0
            x = _block_forward(chain.blocks[j], x, chain.params[j])[0]
        grad_x, grads = _block_backward(chain.blocks[i], x, params, mean2, invstd2,
                                        grad_y)
        return (None, None, None, grad_x, *grads)


def residual_chain(blocks: Sequence[nn.Sequential], y0: torch.Tensor,
                   dtype: torch.dtype) -> torch.Tensor:
    """``y = y + block(y)`` for each block, with the backward of the module doc.

    Args:
        blocks: DPSNet residual blocks ``[convbn_3d(C, C), ReLU, convbn_3d(C, C)]``.
        y0: (B,C,D,h,w) the chain's input.
        dtype: the compute dtype (autocast's, else y0's).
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
    chain = _Chain(blocks, params)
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
        r = _batch_norm(bn, F.conv3d(x, w1, padding=1), g, b, update=True)[0].relu_()
        ctx.head = head
        ctx.save_for_backward(x, w1, g, b, w2)
        return F.conv3d(r, w2, padding=1)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        # The comments count the volumes of x's size alive besides x.
        x, w1, g, b, w2 = ctx.saved_tensors
        _, bn, _ = _head_parts(ctx.head)
        conv_backward = torch.ops.aten.convolution_backward
        c = F.conv3d(x, w1, padding=1)
        r, mean, invstd = _batch_norm(bn, c, g, b)
        grad_r, grad_w2, _ = conv_backward(grad_out, r.relu_(), w2, **_CONV_ARGS,
                                           output_mask=[True, True, False])  # c, r, grad_r
        held = [c, grad_r]
        del r, c, grad_r
        grad_x, grad_w1, grad_g, grad_b = _conv_bn_relu_backward(bn, x, w1, g, b, mean, invstd,
                                                                 held)
        return None, grad_x, grad_w1, grad_g, grad_b, grad_w2


def cost_head(head: nn.Sequential, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """DPSNet's ``classify`` = ``[convbn_3d(C, C), ReLU, Conv3d(C, 1)]`` on x, with the backward
    of the module doc. Returns (B,1,D,h,w) in ``dtype``."""
    (conv1, bn), _, conv2 = head
    return _CostHead.apply(head, x.to(dtype), conv1.weight.to(dtype), bn.weight,
                           bn.bias, conv2.weight.to(dtype))
