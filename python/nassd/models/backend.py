"""Which implementation of the nassd ops a model runs, and the memory switches around them.

``ops="fused"`` calls the C++/CUDA kernels (``nassd_ext.<op>``); ``ops="reference"`` calls the
pure-torch definitions (``nassd_ext.reference.<op>``, same signatures). Both compute the same
function, so a model's parameters and outputs do not depend on the choice; only time and memory do.
"""
from __future__ import annotations

import contextlib
from types import ModuleType
from typing import Callable, Iterator, List, Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint as _torch_checkpoint

import nassd_ext

OPS = ("fused", "reference")


def resolve_ops(ops: str) -> ModuleType:
    """The module providing the ops for ``ops`` = ``"fused"`` or ``"reference"``."""
    if ops == "fused":
        return nassd_ext
    if ops == "reference":
        return nassd_ext.reference
    raise ValueError(f"ops must be one of {', '.join(map(repr, OPS))}, got {ops!r}")


def compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype an op should run in: the autocast dtype inside an autocast region, else x's."""
    device_type = x.device.type
    if torch.is_autocast_enabled(device_type):  # device-type argument: torch >= 2.4
        return torch.get_autocast_dtype(device_type)
    return x.dtype


@contextlib.contextmanager
def _frozen_batchnorm_stats(module: nn.Module) -> Iterator[None]:
    # A recomputed forward must not count the batch twice: the BatchNorm buffers are put back
    # after it (through .data, outside autograd's version tracking; the recomputation itself
    # must run unchanged so that it saves the same tensors as the original forward).
    saved = []
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training and m.track_running_stats:
            saved.append((m, [b.detach().clone() for b in m.buffers(recurse=False)]))
    try:
        yield
    finally:
        for m, values in saved:
            for b, v in zip(m.buffers(recurse=False), values):
                b.data.copy_(v)


def checkpointed(enabled: bool, module: Optional[nn.Module], fn: Callable, *args):
    """``fn(*args)`` under activation checkpointing when ``enabled`` and gradients are on.

    ``module`` owns the BatchNorm layers ``fn`` uses (None: it has none); their running
    statistics are updated by the first forward only, not again when backward recomputes it, so
    the model's state is the same with and without checkpointing.
    """
    if not (enabled and torch.is_grad_enabled()):
        return fn(*args)
    calls = [0]

    def body(*inner):
        calls[0] += 1
        if calls[0] == 1:
            return fn(*inner)
        if module is None:
            return fn(*inner)
        with _frozen_batchnorm_stats(module):
            return fn(*inner)

    return _torch_checkpoint(body, *args, use_reentrant=False)


class SliceNet(nn.Module):
    """The slice-wise 2D network of DESIGN §3.2: conv3x3 (no bias) + LeakyReLU per layer.

    Holds the weights; :meth:`forward` runs them on every depth slice of a volume through
    ``slice_net`` of the selected ops. Under ``ops="reference"`` with ``checkpoint`` the slices are
    run in chunks, each under ``torch.utils.checkpoint`` (plain PyTorch's best), so the loop does
    not keep every slice's activations; the fused op recomputes chunks by itself.

    Args:
        in_channels: channels of a slice, ``shared`` channels included.
        widths: output channels of each layer (the last is the output).
        dilations: one per layer; padding = dilation.
        negative_slope: LeakyReLU slope.
    """

    def __init__(self, in_channels: int, widths: Sequence[int], dilations: Sequence[int],
                 negative_slope: float = 0.1):
        super().__init__()
        if len(widths) != len(dilations):
            raise ValueError(f"widths and dilations must have equal length, got {len(widths)} "
                             f"widths and {len(dilations)} dilations")
        self.dilations = [int(d) for d in dilations]
        self.negative_slope = float(negative_slope)
        self.weights = nn.ParameterList()
        cin = in_channels
        for cout in widths:
            w = torch.empty(cout, cin, 3, 3)
            nn.init.xavier_uniform_(w)
            self.weights.append(nn.Parameter(w))
            cin = cout

    @property
    def out_channels(self) -> int:
        return int(self.weights[-1].shape[0])

    def forward(self, volume: torch.Tensor, shared: Optional[torch.Tensor] = None,
                reduce: str = "sum", ops: str = "fused", checkpoint: bool = False,
                chunk: Optional[int] = None) -> torch.Tensor:
        """volume (B,C,S,H,W), shared (B,Cs,H,W) or None -> see ``nassd_ext.slice_net``."""
        dtype = compute_dtype(volume)
        volume = volume.to(dtype)
        shared = shared.to(dtype) if shared is not None else None
        weights: List[torch.Tensor] = [w.to(dtype) for w in self.weights]
        impl = resolve_ops(ops)
        if ops == "fused" or not (checkpoint and torch.is_grad_enabled()):
            return impl.slice_net(volume, weights, self.dilations, shared=shared,
                                  negative_slope=self.negative_slope, reduce=reduce, chunk=chunk)
        return self._checkpointed_reference(volume, weights, shared, reduce, chunk)

    def _checkpointed_reference(self, volume, weights, shared, reduce, chunk):
        S = volume.shape[2]
        step = max(1, int(chunk)) if chunk else 1
        inner = "none" if reduce == "none" else "sum"

        def run(v, s, *ws):
            return nassd_ext.reference.slice_net(v, list(ws), self.dilations, shared=s,
                                                 negative_slope=self.negative_slope, reduce=inner)

        parts = [_torch_checkpoint(run, volume[:, :, s0:s0 + step], shared, *weights,
                                   use_reentrant=False) for s0 in range(0, S, step)]
        if reduce == "none":
            return torch.cat(parts, 2)
        total = torch.stack(parts, 0).sum(0)
        if reduce == "normalized_sum":
            # As nassd_ext.reference.normalized_slice_sum: normalise in the op-math dtype.
            opmath = torch.float64 if total.dtype == torch.float64 else torch.float32
            return F.normalize(total.to(opmath), dim=1, eps=1e-12).to(total.dtype)
        return total
