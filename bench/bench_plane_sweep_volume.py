"""Benchmark of nassd_ext.plane_sweep_volume against nassd_ext.reference.plane_sweep_volume.

Times the forward and the forward + backward (to ref and src) of the kernel and of the pure-torch
reference (sampling grid + grid_sample) in the same run, on realistic plane-sweep geometry
(DPSNet planes, plane 0 at infinity, a small camera motion); with ``per_pixel`` the same planes
as per-pixel hypotheses (B,D,H,W). On CUDA the gradient to src is a scatter with atomics, chosen
by NASSD_PLANE_SWEEP_SCATTER (``atomic``, the default, or ``tiled``); ``scatter`` sets it for
the run and names it in the rows' mode, so both are timed in one process. CPU: median of time.perf_counter over
the iterations after warm-up. CUDA: median of torch.cuda.Event timings after warm-up, and the peak
memory allocated above the inputs.

    PYTHONPATH=.:python python bench/bench_plane_sweep_volume.py --device cpu
"""
from __future__ import annotations

import math
import os
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

import nassd_ext  # noqa: E402
from nassd_ext import reference  # noqa: E402

# (B, C, D, H, W); the first is the DPSNet feature resolution of a 640x480 image (1/4).
DEFAULT_SIZES: Tuple[Tuple[int, int, int, int, int], ...] = ((1, 32, 64, 120, 160),)
DEFAULT_MODES: Tuple[Tuple[str, int], ...] = (("concat", 1), ("warp", 1), ("correlation", 8))


def make_inputs(size: Sequence[int], device, dtype, seed: int = 0, mindepth: float = 0.5,
                per_pixel: bool = False):
    """Features, cameras, a small motion and DPSNet planes (depth mindepth * D / k, k = 0..D-1),
    as (B,D) or, with per_pixel, the same depths for every pixel as (B,D,H,W)."""
    B, C, D, H, W = size
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(B, C, H, W, generator=g)
    src = torch.randn(B, C, H, W, generator=g)
    K = torch.tensor([[0.9 * W, 0.0, (W - 1) / 2], [0.0, 0.9 * W, (H - 1) / 2], [0.0, 0.0, 1.0]])
    K = K.expand(B, 3, 3).contiguous()
    angle = 0.02
    c, s = math.cos(angle), math.sin(angle)
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, :3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    T[:, :3, 3] = torch.tensor([0.1, 0.01, 0.02])
    k = torch.arange(D, dtype=torch.float32)
    depths = (mindepth * D / k).expand(B, D).contiguous()  # k = 0: inf, the plane at infinity
    if per_pixel:
        depths = depths[:, :, None, None].expand(B, D, H, W).contiguous()
    return (ref.to(device, dtype), src.to(device, dtype), K.to(device), K.to(device), T.to(device),
            depths.to(device))


def run(device="cpu", sizes: Sequence[Sequence[int]] = DEFAULT_SIZES, dtype=torch.float32,
        warmup: int = 2, iters: int = 5,
        modes: Sequence[Tuple[str, int]] = DEFAULT_MODES, per_pixel: bool = False,
        scatter: Optional[str] = None, passes: Sequence[str] = ("fwd", "fwd+bwd")) -> List[Dict]:
    """Time kernel and reference; one row per (size, mode, pass), in the format of
    :func:`_timing.measure` plus ``mode`` (with "(per-pixel depths)" for per_pixel and
    "(scatter=...)" for scatter). ratio = reference / kernel."""
    if scatter is None:
        return _run(torch.device(device), sizes, dtype, warmup, iters, modes, per_pixel, passes)
    before = os.environ.get(_SCATTER)
    os.environ[_SCATTER] = scatter
    try:
        rows = _run(torch.device(device), sizes, dtype, warmup, iters, modes, per_pixel, passes)
    finally:
        if before is None:
            del os.environ[_SCATTER]
        else:
            os.environ[_SCATTER] = before
    for row in rows:
        row["mode"] += f"(scatter={scatter})"
    return rows


_SCATTER = "NASSD_PLANE_SWEEP_SCATTER"


def _run(device, sizes, dtype, warmup, iters, modes, per_pixel, passes) -> List[Dict]:
    rows = []
    for size in sizes:
        ref, src, K_ref, K_src, T, depths = make_inputs(size, device, dtype, per_pixel=per_pixel)
        for mode, groups in modes:
            for pass_name in passes:
                backward = pass_name == "fwd+bwd"
                r = ref.detach().requires_grad_(backward)
                s = src.detach().requires_grad_(backward)
                upstream = {}

                def step(op, r=r, s=s, backward=backward, mode=mode, groups=groups, upstream=upstream):
                    out = op(r, s, K_ref, K_src, T, depths, mode=mode, groups=groups)
                    if backward:
                        if "grad" not in upstream:
                            upstream["grad"] = torch.randn_like(out)
                        torch.autograd.backward(out, upstream["grad"])
                        r.grad = s.grad = None

                with torch.set_grad_enabled(backward):
                    row = _timing.measure("plane_sweep_volume", "x".join(map(str, size)), dtype,
                                          pass_name, lambda: step(nassd_ext.plane_sweep_volume),
                                          lambda: step(reference.plane_sweep_volume), device,
                                          warmup, iters)
                row["mode"] = mode if mode != "correlation" else f"correlation(G={groups})"
                if per_pixel:
                    row["mode"] += "(per-pixel depths)"
                rows.append(row)
                upstream.clear()
    return rows


def main(argv=None) -> None:
    _timing.op_bench_main("plane_sweep_volume", __doc__, run, "BxCxDxHxW", DEFAULT_SIZES, argv, ("mode",))


if __name__ == "__main__":
    main()
