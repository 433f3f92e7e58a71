"""Where the time of one op call goes on a GPU: the CUDA kernels it launches, by device time.

    python bench/profile_ops.py   # plane sweep (concat, correlation; both scatters; plane and
                                  # per-pixel depths), the consistency loss, the normalised slice
                                  # sum and the soft-argmin

Prints torch.profiler's table of device time per kernel for forward and forward+backward, so a
benchmark's wall time can be split into kernel time and launch/host overhead.
"""
from __future__ import annotations

import os
import sys

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_depth_normal_consistency  # noqa: E402
import bench_plane_sweep_volume  # noqa: E402

import nassd_ext  # noqa: E402


def show(title: str, fn, iters: int = 5, host: bool = False) -> None:
    """Device time per kernel; with host=True also host time per call (the autograd engine, the
    dispatcher, launches), for ops whose kernels are shorter than their host path."""
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
    print(f"== {title} ({iters} calls)")
    table = prof.key_averages()
    print(table.table(sort_by="self_device_time_total", row_limit=8, max_name_column_width=70))
    if host:
        print(table.table(sort_by="self_cpu_time_total", row_limit=12, max_name_column_width=70))


def main() -> None:
    device = torch.device("cuda")
    ref, src, K_ref, K_src, T, depths = bench_plane_sweep_volume.make_inputs((4, 32, 64, 120, 160),
                                                                            device, torch.float32)
    for mode, groups in (("concat", 1), ("correlation", 8)):
        r, s = ref.detach().requires_grad_(), src.detach().requires_grad_()
        out = nassd_ext.plane_sweep_volume(r, s, K_ref, K_src, T, depths, mode, groups)
        grad = torch.randn_like(out)
        show(f"plane_sweep_volume {mode} fwd", lambda: nassd_ext.plane_sweep_volume(
            ref, src, K_ref, K_src, T, depths, mode, groups))
        show(f"plane_sweep_volume {mode} fwd+bwd", lambda: torch.autograd.backward(
            nassd_ext.plane_sweep_volume(r, s, K_ref, K_src, T, depths, mode, groups), grad))
    # The tiled scatter of the gradient to src (NASSD_PLANE_SWEEP_SCATTER), against the default.
    r, s = ref.detach().requires_grad_(), src.detach().requires_grad_()
    grad = torch.randn_like(nassd_ext.plane_sweep_volume(r, s, K_ref, K_src, T, depths, "concat"))
    os.environ["NASSD_PLANE_SWEEP_SCATTER"] = "tiled"
    try:
        show("plane_sweep_volume concat fwd+bwd, tiled scatter", lambda: torch.autograd.backward(
            nassd_ext.plane_sweep_volume(r, s, K_ref, K_src, T, depths, "concat"), grad))
    finally:
        del os.environ["NASSD_PLANE_SWEEP_SCATTER"]
    # Per-pixel depths: a projection per pixel and plane.
    ref, src, K_ref, K_src, T, depths = bench_plane_sweep_volume.make_inputs(
        (4, 32, 64, 120, 160), device, torch.float32, per_pixel=True)
    r, s = ref.detach().requires_grad_(), src.detach().requires_grad_()
    grad = torch.randn_like(nassd_ext.plane_sweep_volume(r, s, K_ref, K_src, T, depths, "concat"))
    show("plane_sweep_volume concat fwd+bwd, per-pixel depths", lambda: torch.autograd.backward(
        nassd_ext.plane_sweep_volume(r, s, K_ref, K_src, T, depths, "concat"), grad))
    depth, normal, K, mask = bench_depth_normal_consistency.make_inputs((4, 480, 640), device,
                                                                        torch.float32)
    d, n = depth.detach().requires_grad_(), normal.detach().requires_grad_()
    show("depth_normal_consistency fwd+bwd",
         lambda: nassd_ext.depth_normal_consistency(d, n, K, mask).backward(), host=True)
    x = torch.randn(4, 8, 3, 480, 640, device=device, requires_grad=True)
    g = torch.randn(4, 3, 480, 640, device=device)
    show("normalized_slice_sum fwd+bwd",
         lambda: torch.autograd.backward(nassd_ext.normalized_slice_sum(x), g), host=True)
    cost = torch.randn(1, 1, 64, 120, 160, device=device, requires_grad=True)
    planes = (0.5 * 64 / torch.arange(64, dtype=torch.float32)).expand(1, 64).contiguous().to(device)
    grad_depth = torch.randn(1, 1, 480, 640, device=device)
    show("soft_argmin_depth fwd+bwd", lambda: torch.autograd.backward(
        nassd_ext.soft_argmin_depth(cost, planes, 4), grad_depth), host=True)


if __name__ == "__main__":
    main()
