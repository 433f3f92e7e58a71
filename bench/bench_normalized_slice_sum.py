"""Benchmark of nassd_ext.normalized_slice_sum against nassd_ext.reference.normalized_slice_sum.

Times the forward and the forward + backward of the fused sum-over-slices-and-normalise kernel
and of the pure-torch reference (``F.normalize(x.sum(1), dim=1)``) in the same run, at NNet's
sizes (S = D/8 slices of a 3-channel output).

    PYTHONPATH=.:python python bench/bench_normalized_slice_sum.py --device cpu
"""
from __future__ import annotations

import os
import sys
from typing import Dict, List, Sequence, Tuple

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

import nassd_ext  # noqa: E402
from nassd_ext import reference  # noqa: E402

# (B, S, C, H, W): NNet on 64 planes (S = 8) at 320x240 and at 640x480.
DEFAULT_SIZES: Tuple[Tuple[int, ...], ...] = ((4, 8, 3, 240, 320), (1, 8, 3, 480, 640))


def run(device="cpu", sizes: Sequence[Sequence[int]] = DEFAULT_SIZES, dtype=torch.float32,
        warmup: int = 3, iters: int = 20) -> List[Dict]:
    """Time kernel and reference; one row per (size, pass).

    Each row: op, size "BxSxCxHxW", dtype, pass ("fwd" or "fwd+bwd"), kernel_ms, reference_ms,
    ratio (reference / kernel: how many times faster the kernel is), and on CUDA peak_mb /
    reference_peak_mb above the inputs (None on CPU).
    """
    device = torch.device(device)
    rows = []
    for size in sizes:
        g = torch.Generator().manual_seed(0)
        x0 = torch.randn(tuple(size), generator=g).to(device, dtype)
        grad = torch.randn(size[0], size[2], size[3], size[4], generator=g).to(device, dtype)
        for pass_name in ("fwd", "fwd+bwd"):
            backward = pass_name == "fwd+bwd"
            x = x0.detach().requires_grad_(backward)

            def step(op, x=x, backward=backward):
                y = op(x)
                if backward:
                    y.backward(grad)
                    x.grad = None

            with torch.set_grad_enabled(backward):
                rows.append(_timing.measure(
                    "normalized_slice_sum", "x".join(map(str, size)), dtype, pass_name,
                    lambda: step(nassd_ext.normalized_slice_sum),
                    lambda: step(reference.normalized_slice_sum), device, warmup, iters))
    return rows


def main(argv=None) -> None:
    _timing.op_bench_main("normalized_slice_sum", __doc__, run, "BxSxCxHxW", DEFAULT_SIZES, argv, ())


if __name__ == "__main__":
    main()
