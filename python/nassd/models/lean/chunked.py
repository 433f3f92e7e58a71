"""Backward pieces of 3D conv-BatchNorm(-ReLU) layers that work through the depth planes in
chunks, so that a layer's backward needs no volume besides the ones it must return.

Used by :mod:`~nassd.models.lean.layers` and :mod:`~nassd.models.lean.stem`. The convolutions
are 3x3x3 with padding 1 (DPSNet's ``convbn_3d``): output planes ``[a, b)`` read the input's
planes ``[a-1, b+1)`` (:func:`halo`), and the input gradient of planes ``[a, b)`` reads the output
gradient's planes ``[a-1, b+1)`` (:func:`input_grad_`).
"""
from __future__ import annotations

from typing import Callable, List, Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

# A chunk holds at most this many elements (4 planes of 32x270x480: 1080p), and at most an
# eighth of the volume: its float32 temporaries (two, in the BatchNorm gradient) then stay
# under half a bf16 volume at every size.
CHUNK_ELEMENTS = 2 ** 24
CHUNKS_AT_LEAST = 8
CONV_ARGS = dict(bias_sizes=None, stride=[1, 1, 1], padding=[1, 1, 1], dilation=[1, 1, 1],
                 transposed=False, output_padding=[0, 0, 0], groups=1)
HALO_ARGS = dict(CONV_ARGS, padding=[0, 1, 1])


# ATen's CPU convolution takes oneDNN for a batch of one only when the input's N*C*D*h exceeds
# this; below it, im2col kernels run with a 27C-row column buffer, about 5x slower per voxel
# for 32 channels at 60x80 (forward, input and weight gradient alike). On the CPU a chunk's
# halo (planes + 2) is made at least that large, within CHUNK_ELEMENTS.
ONEDNN_MIN_NCDH = 20480
ONEDNN_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def onednn_planes(x: torch.Tensor) -> int:
    """Fewest planes a chunk of x (B,C,D,h,w) needs as a CPU convolution's input for oneDNN
    (N*C*D*h > ONEDNN_MIN_NCDH); 0 where that rule does not apply (GPU, float64, B > 1)."""
    B, C, _, h, _ = x.shape
    if x.device.type != "cpu" or x.dtype not in ONEDNN_DTYPES or B != 1:
        return 0
    return ONEDNN_MIN_NCDH // max(1, C * h) + 1


def chunk_planes(x: torch.Tensor) -> int:
    """Planes per chunk of a (B,C,D,h,w) volume (CHUNK_ELEMENTS, CHUNKS_AT_LEAST, and on the CPU
    :func:`onednn_planes` with the halo, for the last, shorter chunk too where a step within
    CHUNK_ELEMENTS allows), at least 2."""
    B, C, D, h, w = x.shape
    per_plane = max(1, B * C * h * w)
    least = onednn_planes(x) - 2
    elements = max(per_plane * D // CHUNKS_AT_LEAST, least * per_plane)
    step = max(2, min(D, min(CHUNK_ELEMENTS, elements) // per_plane))
    return _with_long_tail(step, D, least, min(D, CHUNK_ELEMENTS // per_plane))


def _with_long_tail(step: int, planes: int, least: int, longest: int) -> int:
    """The first step from ``step`` to ``longest`` whose last chunk (planes mod step) is empty
    or at least ``least`` planes; ``step`` if none is."""
    if least <= 0:
        return step
    return next((s for s in range(step, longest + 1)
                 if planes % s == 0 or planes % s >= least), step)


def pool_chunk_planes(y: torch.Tensor, step: int) -> int:
    """Output planes per chunk of a depth-halving convolution (kernel 2, stride 2 along depth) of
    y: half the ``step`` of y's own chunks (as many input planes), and on the CPU enough input
    planes for oneDNN (:func:`onednn_planes`), the last chunk's too where it can be, within
    CHUNK_ELEMENTS."""
    B, C, D, h, w = y.shape
    cap = min(max(1, D // 2), max(1, CHUNK_ELEMENTS // max(1, 2 * B * C * h * w)))
    least = -(-onednn_planes(y) // 2)
    return _with_long_tail(max(1, step // 2, min(least, cap)), D // 2, least, cap)


def chunks(planes: int, step: int) -> List[Tuple[int, int]]:
    return [(a, min(a + step, planes)) for a in range(0, planes, step)]


def pad_planes(x: torch.Tensor, a: int, b: int, planes: int) -> torch.Tensor:
    """x holding planes ``[max(a,0), min(b,planes))`` of a volume, zero planes added for the
    ones of ``[a, b)`` outside ``0..planes-1`` (the convolution's depth padding)."""
    before, after = max(0, -a), max(0, b - planes)
    return F.pad(x, (0, 0, 0, 0, before, after)) if before or after else x


def halo(x: torch.Tensor, a: int, b: int) -> torch.Tensor:
    """Planes ``[a-1, b+1)`` of x (B,C,D,h,w), zero outside ``0..D-1``: what output planes
    ``[a, b)`` of a 3x3x3 convolution with padding 1 read (convolve with depth padding 0)."""
    D = x.shape[2]
    return pad_planes(x[:, :, max(a - 1, 0):min(b + 1, D)], a - 1, b + 1, D)


def accumulate(total: Optional[torch.Tensor], part: torch.Tensor) -> torch.Tensor:
    """total + part in float32 (float64 for float64): chunks' weight gradients."""
    part = part.to(torch.float64 if part.dtype == torch.float64 else torch.float32)
    return part if total is None else total.add_(part)


def weight_grad(grad_out: torch.Tensor, inputs: Callable[[int, int], torch.Tensor],
                weight: torch.Tensor, step: int) -> torch.Tensor:
    """dL/dW of ``conv3d(x, W, padding=1)`` from dL/dy, chunk by chunk; ``inputs(a, b)`` gives
    x's planes ``[a-1, b+1)`` (:func:`halo`). Float32 (float64 for float64)."""
    total = None
    for a, b in chunks(grad_out.shape[2], step):
        gw = torch.ops.aten.convolution_backward(grad_out[:, :, a:b], inputs(a, b), weight,
                                                 **HALO_ARGS, output_mask=[False, True, False])[1]
        total = accumulate(total, gw)
    return total


def input_grad_(grad: torch.Tensor, weight: torch.Tensor, step: int) -> torch.Tensor:
    """grad <- dL/dx of ``y = conv3d(x, W, padding=1)``, in place, given grad = dL/dy.

    ``dL/dx[d] = sum_k W_k^T dL/dy[d + 1 - k]``: a transposed convolution of dL/dy's planes
    ``[a-1, b+1)`` with depth padding 2 gives planes ``[a, b)``. Written over dL/dy chunk by
    chunk, keeping a copy of the one original plane (b-1) that the next chunk reads. W must map
    C channels to C (the buffer is reused).
    """
    if weight.shape[0] != weight.shape[1]:
        raise ValueError(f"input_grad_ reuses the gradient's buffer: the weight must map C to C "
                         f"channels, got shape {tuple(weight.shape)}")
    D = grad.shape[2]
    before = None  # original plane a-1
    for a, b in chunks(D, step):
        rest = grad[:, :, a:min(b + 1, D)]
        x = rest if before is None else torch.cat([before, rest], 2)
        x = pad_planes(x, a - 1, b + 1, D)
        out = F.conv_transpose3d(x, weight, padding=(2, 1, 1))
        before = grad[:, :, b - 1:b].clone()
        grad[:, :, a:b].copy_(out)
        del x, out
    return grad


def uses_batch_stats(bn: nn.BatchNorm3d) -> bool:
    """Whether ``bn`` normalises with the batch's statistics (train mode, or no running ones)."""
    return bn.training or (bn.running_mean is None and bn.running_var is None)


class ChunkedBN:
    """``z = BN(y)`` (``relu``: ``relu(BN(y))``) applied and differentiated chunk by chunk.

    Train mode (batch statistics, those of the forward): ``dy = gamma * invstd * (gm - mean(gm)
    - xhat * mean(gm * xhat))``, ``gm = dz`` (times ``[z > 0]`` with the ReLU), ``xhat = (y -
    mean) * invstd``, the means over (B, D, h, w): :meth:`accumulate` sees every chunk before
    :meth:`grad`. Eval mode: ``dy = gamma * invstd * gm`` with the running statistics.
    ``d gamma = sum gm * xhat`` and ``d beta = sum gm`` in both (:attr:`sum_gx`, :attr:`sum_g`).
    """

    def __init__(self, bn: nn.BatchNorm3d, gamma, beta, mean, invstd, acc: torch.dtype,
                 relu: bool = True):
        self.batch = uses_batch_stats(bn)
        if not self.batch:
            mean, invstd = bn.running_mean, (bn.running_var + bn.eps).rsqrt()
        view = (1, -1, 1, 1, 1)
        self.mean, self.invstd = mean.to(acc).view(view), invstd.to(acc).view(view)
        self.gamma, self.beta = gamma.to(acc).view(view), beta.to(acc).view(view)
        self.acc, self.relu, self.count = acc, relu, 0
        self.sum_g = torch.zeros(gamma.shape[0], dtype=acc, device=gamma.device)
        self.sum_gx = torch.zeros_like(self.sum_g)

    def _masked(self, y, g):
        # Two temporaries of the chunk's size in float32 (xhat, gm), besides a mask.
        xhat = y.to(self.acc, copy=True).sub_(self.mean).mul_(self.invstd)
        gm = g.to(self.acc, copy=True)
        if self.relu:
            gm.mul_(torch.addcmul(self.beta, xhat, self.gamma) > 0)
        return xhat, gm

    def accumulate(self, y: torch.Tensor, g: torch.Tensor) -> None:
        xhat, gm = self._masked(y, g)
        self.count += gm.numel() // gm.shape[1]
        self.sum_g += gm.sum((0, 2, 3, 4))
        self.sum_gx += xhat.mul_(gm).sum((0, 2, 3, 4))

    def grad(self, y: torch.Tensor, g: torch.Tensor, sums: bool = True) -> torch.Tensor:
        """dL/dy of a chunk (y's dtype); in eval mode the sums are taken here (no first pass),
        unless ``sums`` is off (a chunk's gradient taken again)."""
        xhat, gm = self._masked(y, g)
        if self.batch:
            gm -= (self.sum_g / self.count).view(1, -1, 1, 1, 1)
            gm -= xhat.mul_((self.sum_gx / self.count).view(1, -1, 1, 1, 1))
        elif sums:
            self.sum_g += gm.sum((0, 2, 3, 4))
            self.sum_gx += (xhat * gm).sum((0, 2, 3, 4))
        return gm.mul_(self.gamma * self.invstd).to(y.dtype)

    def backward_(self, y: torch.Tensor, grad: torch.Tensor, step: int,
                  out: Optional[torch.Tensor] = None, sums_taken: bool = False) -> torch.Tensor:
        """dL/dy from y (pre-BN) and grad (dL/dz), written over ``out``: grad (default) or y
        (each chunk is read before it is written). ``sums_taken``: :meth:`accumulate` has
        already seen every chunk."""
        out = grad if out is None else out
        spans = chunks(y.shape[2], step)
        if self.batch and not sums_taken:
            for a, b in spans:
                self.accumulate(y[:, :, a:b], grad[:, :, a:b])
        for a, b in spans:
            out[:, :, a:b].copy_(self.grad(y[:, :, a:b], grad[:, :, a:b]))
        return out

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        """z of a chunk, as a new tensor in y's dtype."""
        scale = self.gamma * self.invstd
        z = y.to(self.acc, copy=True).mul_(scale).add_(self.beta - self.mean * scale)
        return (z.clamp_(min=0) if self.relu else z).to(y.dtype)

    def apply_(self, y: torch.Tensor, step: int) -> torch.Tensor:
        """y <- z in place, chunk by chunk (no second volume)."""
        for a, b in chunks(y.shape[2], step):
            y[:, :, a:b].copy_(self.forward(y[:, :, a:b]))
        return y

    def halo(self, y: torch.Tensor, a: int, b: int) -> torch.Tensor:
        """z's planes ``[a-1, b+1)`` from y's, zero outside the volume (padding of z, not y)."""
        D = y.shape[2]
        return pad_planes(self.forward(y[:, :, max(a - 1, 0):min(b + 1, D)]), a - 1, b + 1, D)
