"""All op benchmarks in one run: kernels against the pure-torch references, on one device.

For every op and size: median forward and forward+backward time of the kernel and of the
reference measured in the same run, their ratio, peak memory above the inputs (CUDA), and the
floor — the bytes that must move (inputs read once, outputs written once) over the copy bandwidth
measured in this run — with the kernel's fraction of it.

    PYTHONPATH=.:python python bench/bench_ops.py --device cpu
    python bench/bench_ops.py --device cuda --json bench/results/ops-h100.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402
import bench_depth_normal_consistency  # noqa: E402
import bench_normalized_slice_sum  # noqa: E402
import bench_plane_sweep_volume  # noqa: E402
import bench_soft_argmin_depth  # noqa: E402

import nassd_ext  # noqa: E402

# Sizes of the GPU benchmark: features at 1/4 of the image, C=32, D=64 (and D=192).
CUDA_SIZES = {
    "plane_sweep_volume": [(4, 32, 64, 60, 80), (4, 32, 64, 120, 160), (1, 32, 64, 240, 320),
                           (1, 32, 64, 270, 480), (1, 32, 192, 120, 160)],
    "depth_normal_consistency": [(4, 240, 320), (4, 480, 640), (2, 960, 1280), (2, 1080, 1920)],
    "normalized_slice_sum": [(4, 8, 3, 120, 160), (1, 8, 3, 270, 480), (4, 8, 3, 480, 640)],
    "soft_argmin_depth": [(4, 64, 60, 80), (1, 64, 120, 160), (1, 64, 270, 480)],
}
CPU_SIZES = {
    "plane_sweep_volume": [(1, 32, 64, 120, 160)],
    "depth_normal_consistency": [(4, 240, 320)],
    "normalized_slice_sum": [(4, 8, 3, 240, 320)],
    "soft_argmin_depth": [(1, 64, 60, 80)],
}


def _bytes(row: Dict) -> int:
    """Bytes a pass must move at least: every input read once, every output written once."""
    size = [int(v) for v in row["size"].split("x")]
    item = torch.empty((), dtype=getattr(torch, row["dtype"])).element_size()
    bwd = row["pass"] == "fwd+bwd"
    if row["op"] == "plane_sweep_volume":
        B, C, D, H, W = size
        out_c = {"concat": 2 * C, "warp": C}.get(row["mode"].split("(")[0], None)
        out_c = out_c if out_c is not None else int(row["mode"].split("G=")[1].split(")")[0])
        feats = 2 * B * C * H * W  # ref and src (src has the size of ref here)
        vol = B * out_c * D * H * W
        # backward: read the volume's gradient and the features again, write both feature grads
        return item * (feats + vol + (vol + 2 * feats + feats if bwd else 0))
    if row["op"] == "depth_normal_consistency":
        B, H, W = size
        maps = B * 4 * H * W  # depth + normal (+ the mask, counted as one byte per pixel below)
        return item * (maps + (2 * maps if bwd else 0)) + B * H * W
    if row["op"] == "normalized_slice_sum":
        B, S, C, H, W = size
        x, y = B * S * C * H * W, B * C * H * W
        return item * (x + y + (y + x + x if bwd else 0))
    if row["op"] == "soft_argmin_depth":
        B, D, h, w = size
        cost, depth = B * D * h * w, B * 16 * h * w  # the depth is float32, 4h x 4w
        # backward: read the cost and the depth's gradient, write the cost's gradient
        return item * (cost + (2 * cost if bwd else 0)) + 4 * (depth + (depth if bwd else 0))
    raise KeyError(row["op"])


def run(device: torch.device, dtype: torch.dtype, warmup: int, iters: int) -> List[Dict]:
    sizes = CUDA_SIZES if device.type == "cuda" else CPU_SIZES
    rows = []
    rows += bench_plane_sweep_volume.run(device, sizes["plane_sweep_volume"], dtype, warmup, iters)
    if device.type == "cuda":
        # The scatter of the gradient to src through shared memory, against the default above.
        rows += bench_plane_sweep_volume.run(device, sizes["plane_sweep_volume"], dtype, warmup,
                                             iters, scatter="tiled", passes=("fwd+bwd",))
        # Per-pixel depths: a projection per pixel and plane instead of per plane.
        rows += bench_plane_sweep_volume.run(device, [(4, 32, 64, 120, 160)], dtype, warmup, iters,
                                             modes=(("concat", 1),), per_pixel=True)
    rows += bench_depth_normal_consistency.run(device, sizes["depth_normal_consistency"], dtype,
                                              warmup, iters)
    rows += bench_normalized_slice_sum.run(device, sizes["normalized_slice_sum"], dtype, warmup, iters)
    rows += bench_soft_argmin_depth.run(device, sizes["soft_argmin_depth"], dtype, warmup, iters)
    bandwidth = _timing.copy_bandwidth_gbs(device, 1024 if device.type == "cuda" else 256)
    for row in rows:
        row.setdefault("mode", "")
        row["floor_ms"] = _bytes(row) / (bandwidth * 1e9) * 1e3
        row["floor_fraction"] = row["floor_ms"] / row["kernel_ms"]
    return rows, bandwidth


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--dtype", choices=sorted(_timing.DTYPES), default="float32")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--json", help="write the rows and the run's facts to this file")
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    device = torch.device(args.device)
    rows, bandwidth = run(device, _timing.DTYPES[args.dtype], args.warmup, args.iters)
    facts = {"card": _timing.device_name(device), "torch": torch.__version__,
             "commit": _timing.git_commit(), "copy_bandwidth_gbs": bandwidth,
             "command": "python bench/bench_ops.py " + " ".join(argv if argv is not None else sys.argv[1:]),
             "build": {k: v for k, v in nassd_ext.build_info().items() if k != "parallel_info"},
             # Settings that change the references' speed as much as the kernels': torch's CPU
             # kernel ISA and its allocator's huge pages (THP_MEM_ALLOC_ENABLE=1).
             "environment": {"cpu_capability": torch.backends.cpu.get_cpu_capability(),
                             "THP_MEM_ALLOC_ENABLE": os.environ.get("THP_MEM_ALLOC_ENABLE", "")}}
    for row in rows:
        row.update(card=facts["card"], torch=facts["torch"], commit=facts["commit"])
    print(f"ops on {facts['card']}; torch {facts['torch']}; commit {facts['commit']}; "
          f"copy bandwidth {bandwidth:.0f} GB/s (read+write)")
    print(_timing.format_rows(rows, extra=["mode", "floor_ms", "floor_fraction"]))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"facts": facts, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
