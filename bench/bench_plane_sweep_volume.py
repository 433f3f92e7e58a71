"""Benchmark of nassd_ext.plane_sweep_volume against nassd_ext.reference.plane_sweep_volume.

Times the forward and the forward + backward (to ref and src) of the kernel and of the pure-torch
reference (sampling grid + grid_sample) in the same run, on realistic plane-sweep geometry
(DPSNet planes, plane 0 at infinity, a small camera motion). CPU: median of time.perf_counter over
the iterations after warm-up. CUDA: median of torch.cuda.Event timings after warm-up, and the peak
memory allocated above the inputs.

    PYTHONPATH=.:python python bench/bench_plane_sweep_volume.py --device cpu
"""
from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch

import nassd_ext
from nassd_ext import reference

# (B, C, D, H, W); the first is the DPSNet feature resolution of a 640x480 image (1/4).
DEFAULT_SIZES: Tuple[Tuple[int, int, int, int, int], ...] = ((1, 32, 64, 120, 160),)
DEFAULT_MODES: Tuple[Tuple[str, int], ...] = (("concat", 1), ("warp", 1), ("correlation", 8))
DTYPES = {"float32": torch.float32, "float64": torch.float64, "float16": torch.float16,
          "bfloat16": torch.bfloat16}


def make_inputs(size: Sequence[int], device, dtype, seed: int = 0, mindepth: float = 0.5):
    """Features, cameras, a small motion and DPSNet planes (depth mindepth * D / k, k = 0..D-1)."""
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
    return (ref.to(device, dtype), src.to(device, dtype), K.to(device), K.to(device), T.to(device),
            depths.to(device))


def _time(fns: Sequence[Callable[[], None]], device: torch.device, warmup: int,
          iters: int) -> Tuple[List[float], List[Optional[float]]]:
    """Median milliseconds of each fn over iters runs after warmup runs: wall time, and on CPU
    also the process CPU time (all threads, user + system), which other jobs on the same cores
    do not inflate.

    The functions take turns within every iteration, so that a machine whose load changes during
    the run slows them alike and their ratio stays meaningful.
    """
    for _ in range(warmup):
        for fn in fns:
            fn()
    wall: List[List[float]] = [[] for _ in fns]
    cpu: List[List[float]] = [[] for _ in fns]
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    for _ in range(iters):
        for i, fn in enumerate(fns):
            if device.type == "cuda":
                start = torch.cuda.Event(enable_timing=True)
                stop = torch.cuda.Event(enable_timing=True)
                start.record()
                fn()
                stop.record()
                stop.synchronize()
                wall[i].append(start.elapsed_time(stop))
            else:
                t0, c0 = time.perf_counter(), time.process_time()
                fn()
                wall[i].append(1e3 * (time.perf_counter() - t0))
                cpu[i].append(1e3 * (time.process_time() - c0))
    return ([statistics.median(t) for t in wall],
            [statistics.median(t) if t else None for t in cpu])


def _peak_mb(fn: Callable[[], None], device: torch.device) -> Optional[float]:
    """Peak memory of one run of fn above what was allocated before (the inputs), in MiB."""
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


def run(device="cpu", sizes: Sequence[Sequence[int]] = DEFAULT_SIZES, dtype=torch.float32,
        warmup: int = 2, iters: int = 5,
        modes: Sequence[Tuple[str, int]] = DEFAULT_MODES) -> List[Dict]:
    """Time kernel and reference; one row per (size, mode, pass).

    Each row: op, mode (with the groups of correlation), size "BxCxDxHxW", dtype, pass ("fwd" or
    "fwd+bwd"), kernel_ms, reference_ms, ratio (reference / kernel: how many times faster the
    kernel is); on CPU kernel_cpu_ms / reference_cpu_ms (process CPU time, all threads), on CUDA
    kernel_peak_mb / reference_peak_mb above the inputs.
    """
    device = torch.device(device)
    rows = []
    for size in sizes:
        ref, src, K_ref, K_src, T, depths = make_inputs(size, device, dtype)
        for mode, groups in modes:
            for pass_name in ("fwd", "fwd+bwd"):
                backward = pass_name == "fwd+bwd"
                r = ref.detach().requires_grad_(backward)
                s = src.detach().requires_grad_(backward)
                grad = None

                def step(op):
                    nonlocal grad
                    out = op(r, s, K_ref, K_src, T, depths, mode=mode, groups=groups)
                    if backward:
                        if grad is None:
                            grad = torch.randn_like(out)
                        torch.autograd.backward(out, grad)
                        r.grad = s.grad = None

                def kernel():
                    step(nassd_ext.plane_sweep_volume)

                def ref_op():
                    step(reference.plane_sweep_volume)

                with torch.set_grad_enabled(backward):
                    (kernel_ms, reference_ms), (kernel_cpu, reference_cpu) = _time(
                        (kernel, ref_op), device, warmup, iters)
                    kernel_mb = _peak_mb(kernel, device)
                    reference_mb = _peak_mb(ref_op, device)
                rows.append(dict(
                    op="plane_sweep_volume",
                    mode=mode if mode != "correlation" else f"correlation(G={groups})",
                    size="x".join(map(str, size)), dtype=str(dtype).replace("torch.", ""),
                    **{"pass": pass_name}, kernel_ms=kernel_ms, reference_ms=reference_ms,
                    ratio=reference_ms / kernel_ms, kernel_cpu_ms=kernel_cpu,
                    reference_cpu_ms=reference_cpu, kernel_peak_mb=kernel_mb,
                    reference_peak_mb=reference_mb))
    return rows


def device_name(device) -> str:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"


def format_rows(rows: Sequence[Dict]) -> str:
    head = ["op", "mode", "size", "dtype", "pass", "kernel_ms", "reference_ms", "ratio"]
    if any(r["kernel_cpu_ms"] is not None for r in rows):
        head += ["kernel_cpu_ms", "reference_cpu_ms"]
    if any(r["kernel_peak_mb"] is not None for r in rows):
        head += ["kernel_peak_mb", "reference_peak_mb"]

    def cell(v):
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    table = [head] + [[cell(r[h]) for h in head] for r in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths)) for line in table)


def _parse_size(text: str) -> Tuple[int, ...]:
    size = tuple(int(v) for v in text.lower().split("x"))
    if len(size) != 5:
        raise argparse.ArgumentTypeError(f"size must be BxCxDxHxW, got {text!r}")
    return size


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--sizes", type=_parse_size, nargs="+", default=list(DEFAULT_SIZES),
                        help="BxCxDxHxW (default: 1x32x64x120x160)")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--iters", type=int, default=5)
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    rows = run(args.device, args.sizes, DTYPES[args.dtype], args.warmup, args.iters)
    info = nassd_ext.build_info()
    print(f"plane_sweep_volume on {args.device}: {device_name(args.device)}; torch "
          f"{torch.__version__}; nassd_ext {info.get('version')}")
    print(format_rows(rows))


if __name__ == "__main__":
    main()
