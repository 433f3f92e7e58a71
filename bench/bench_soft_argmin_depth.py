"""Benchmark of nassd_ext.soft_argmin_depth against nassd_ext.reference.soft_argmin_depth.

Times the forward and the forward + backward of the fused soft-argmin (per-plane upsampling,
softmax over planes, depth = 1 / E[1/z], backward recomputing the softmax) and of the pure-torch
reference (which materialises and keeps the (B,D,H,W) distribution) in the same run, at the
model's sizes: the cost at 1/4 of the image, upsampled by 4.

    PYTHONPATH=.:python python bench/bench_soft_argmin_depth.py --device cpu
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

FACTOR = 4
# (B, D, h, w) of the cost: 64 planes at 320x240 (B=4) and at 640x480 (B=1).
DEFAULT_SIZES: Tuple[Tuple[int, ...], ...] = ((4, 64, 60, 80), (1, 64, 120, 160))


def run(device="cpu", sizes: Sequence[Sequence[int]] = DEFAULT_SIZES, dtype=torch.float32,
        warmup: int = 3, iters: int = 20) -> List[Dict]:
    """Time kernel and reference; one row per (size, pass).

    Each row: op, size "BxDxhxw" (of the cost; the depth is 4h x 4w), dtype, pass ("fwd" or
    "fwd+bwd"), kernel_ms, reference_ms, ratio (reference / kernel), and on CUDA peak_mb /
    reference_peak_mb above the inputs (None on CPU).
    """
    device = torch.device(device)
    rows = []
    for size in sizes:
        B, D, h, w = size
        g = torch.Generator().manual_seed(0)
        cost0 = (3 * torch.randn(B, 1, D, h, w, generator=g)).to(device, dtype)
        k = torch.arange(D, dtype=torch.float32)
        depths = (0.5 * D / k).expand(B, D).contiguous().to(device)  # plane 0 at infinity
        grad = torch.randn(B, 1, FACTOR * h, FACTOR * w, generator=g).to(device)
        for pass_name in ("fwd", "fwd+bwd"):
            backward = pass_name == "fwd+bwd"
            cost = cost0.detach().requires_grad_(backward)

            def step(op, cost=cost, backward=backward):
                depth = op(cost, depths, FACTOR)
                if backward:
                    depth.backward(grad)
                    cost.grad = None

            with torch.set_grad_enabled(backward):
                rows.append(_timing.measure(
                    "soft_argmin_depth", "x".join(map(str, size)), dtype, pass_name,
                    lambda: step(nassd_ext.soft_argmin_depth),
                    lambda: step(reference.soft_argmin_depth), device, warmup, iters))
    return rows


def main(argv=None) -> None:
    _timing.op_bench_main("soft_argmin_depth", __doc__, run, "BxDxhxw", DEFAULT_SIZES, argv, ())


if __name__ == "__main__":
    main()
