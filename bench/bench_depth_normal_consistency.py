"""Benchmark of nassd_ext.depth_normal_consistency against nassd_ext.reference.depth_normal_consistency.

Times the forward and the forward + backward (to depth and normal) of the fused kernel and of the
pure-torch reference (conv2d Sobel + elementwise ops) in the same run, on a depth map with noise,
normals facing the camera, a realistic K and a ground-truth-style validity mask.

    PYTHONPATH=.:python python bench/bench_depth_normal_consistency.py --device cpu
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

# (B, H, W): a training batch of 320x240 crops (the DeMoN resolution).
DEFAULT_SIZES: Tuple[Tuple[int, int, int], ...] = ((4, 240, 320),)


def make_inputs(size: Sequence[int], device, dtype, seed: int = 0):
    """depth (B,1,H,W) in [1,5] m, unit normals towards the camera, K (B,3,3), mask (B,1,H,W)."""
    B, H, W = size
    g = torch.Generator().manual_seed(seed)
    depth = 1 + 4 * torch.rand(B, 1, H, W, generator=g)
    normal = torch.randn(B, 3, H, W, generator=g)
    normal[:, 2] = -normal[:, 2].abs() - 0.5
    normal = normal / normal.norm(dim=1, keepdim=True)
    K = torch.tensor([[0.9 * W, 0.0, (W - 1) / 2], [0.0, 0.9 * W, (H - 1) / 2], [0.0, 0.0, 1.0]])
    K = K.expand(B, 3, 3).contiguous()
    mask = torch.rand(B, 1, H, W, generator=g) > 0.05
    return depth.to(device, dtype), normal.to(device, dtype), K.to(device), mask.to(device)


def run(device="cpu", sizes: Sequence[Sequence[int]] = DEFAULT_SIZES, dtype=torch.float32,
        warmup: int = 3, iters: int = 20) -> List[Dict]:
    """Time kernel and reference (reduction "mean"); one row per (size, pass).

    Each row: op, size "BxHxW", dtype, pass ("fwd" or "fwd+bwd"), kernel_ms, reference_ms,
    ratio (reference / kernel: how many times faster the kernel is), and on CUDA peak_mb /
    reference_peak_mb above the inputs (None on CPU).
    """
    device = torch.device(device)
    rows = []
    for size in sizes:
        depth, normal, K, mask = make_inputs(size, device, dtype)
        for pass_name in ("fwd", "fwd+bwd"):
            backward = pass_name == "fwd+bwd"
            d = depth.detach().requires_grad_(backward)
            n = normal.detach().requires_grad_(backward)

            def step(op, d=d, n=n, backward=backward):
                loss = op(d, n, K, mask)
                if backward:
                    loss.backward()
                    d.grad = n.grad = None

            with torch.set_grad_enabled(backward):
                rows.append(_timing.measure(
                    "depth_normal_consistency", "x".join(map(str, size)), dtype, pass_name,
                    lambda: step(nassd_ext.depth_normal_consistency),
                    lambda: step(reference.depth_normal_consistency), device, warmup, iters))
    return rows


def main(argv=None) -> None:
    _timing.op_bench_main("depth_normal_consistency", __doc__, run, "BxHxW", DEFAULT_SIZES, argv, ())


if __name__ == "__main__":
    main()
