"""Timing, memory and table helpers shared by the op benchmarks in bench/.

CPU: median of time.perf_counter over the iterations after warm-up. CUDA: median of
torch.cuda.Event timings after warm-up, and the peak memory allocated above what was allocated
before the run (the inputs).
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import time
from typing import Callable, Dict, List, Optional, Sequence

import torch

DTYPES = {"float32": torch.float32, "float64": torch.float64, "float16": torch.float16,
          "bfloat16": torch.bfloat16}

COLUMNS = ["op", "size", "dtype", "pass", "kernel_ms", "reference_ms", "ratio"]
CUDA_COLUMNS = ["peak_mb", "reference_peak_mb"]


def time_ms(fn: Callable[[], None], device: torch.device, warmup: int, iters: int) -> float:
    """Median milliseconds of fn over iters runs after warmup runs."""
    for _ in range(warmup):
        fn()
    times: List[float] = []
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        for _ in range(iters):
            start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            stop.record()
            stop.synchronize()
            times.append(start.elapsed_time(stop))
    else:
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def peak_mb(fn: Callable[[], None], device: torch.device) -> Optional[float]:
    """Peak CUDA memory of one run of fn above what was allocated before it, in MiB (None on CPU)."""
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


def measure(op: str, size: str, dtype: torch.dtype, pass_name: str, kernel: Callable[[], None],
            ref: Callable[[], None], device: torch.device, warmup: int, iters: int) -> Dict:
    """One benchmark row: kernel and reference timed in the same run; ratio = reference / kernel."""
    kernel_ms = time_ms(kernel, device, warmup, iters)
    reference_ms = time_ms(ref, device, warmup, iters)
    return {"op": op, "size": size, "dtype": str(dtype).replace("torch.", ""), "pass": pass_name,
            "kernel_ms": kernel_ms, "reference_ms": reference_ms,
            "ratio": reference_ms / kernel_ms, "peak_mb": peak_mb(kernel, device),
            "reference_peak_mb": peak_mb(ref, device)}


def device_name(device) -> str:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"


def format_rows(rows: Sequence[Dict], extra: Sequence[str] = ()) -> str:
    head = COLUMNS + (CUDA_COLUMNS if any(r["peak_mb"] is not None for r in rows) else [])
    head += [c for c in extra if c not in head]

    def cell(v):
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    table = [head] + [[cell(r.get(h, "")) for h in head] for r in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths)) for line in table)


def parse_size(text: str, dims: int, layout: str) -> tuple:
    size = tuple(int(v) for v in text.lower().split("x"))
    if len(size) != dims:
        raise ValueError(f"size must be {layout}, got {text!r}")
    return size


def copy_bandwidth_gbs(device: torch.device, mbytes: int = 1024) -> float:
    """Copy bandwidth of the device, measured now: bytes read + written per second, in GB/s."""
    a = torch.empty(mbytes * 2**20 // 4, dtype=torch.float32, device=device)
    b = torch.empty_like(a)
    ms = time_ms(lambda: b.copy_(a), device, warmup=3, iters=10)
    return 2 * a.numel() * 4 / (ms * 1e-3) / 1e9


def git_commit() -> str:
    """Short hash of the checkout the benchmark runs from: $NASSD_COMMIT, else git, else "unknown"."""
    import os
    import subprocess

    if os.environ.get("NASSD_COMMIT"):
        return os.environ["NASSD_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=False, cwd=__file__.rsplit("/", 1)[0])
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def op_bench_main(op: str, doc: str, run, layout: str, default_sizes, argv=None,
                  extra_columns: Sequence[str] = ()) -> None:
    """The command line of one op's benchmark: parse sizes/dtype/device, run, print the table."""
    import argparse

    import nassd_ext

    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--sizes", type=lambda s: parse_size(s, layout.count("x") + 1, layout),
                        nargs="+", default=list(default_sizes),
                        help=f"{layout} (default: {' '.join('x'.join(map(str, s)) for s in default_sizes)})")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (torch default)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    rows = run(args.device, args.sizes, DTYPES[args.dtype], args.warmup, args.iters)
    print(f"{op} on {args.device}: {device_name(args.device)}; torch {torch.__version__}; "
          f"nassd_ext {nassd_ext.build_info().get('version')}")
    print(format_rows(rows, extra=extra_columns))


def write_results(path: str, facts: Dict, rows: Sequence[Dict]) -> None:
    """``{"facts": ..., "rows": [...]}`` to ``path``, atomically: a run cut short keeps its rows."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump({"facts": facts, "rows": list(rows)}, f, indent=1)
    os.replace(tmp, path)
