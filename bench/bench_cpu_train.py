"""Training step of the demo model on the CPU: convolution weights contiguous vs channels-last.

One step of ``nassd demo``'s model (``nassd.training.demo.DEMO_MODEL``: the full architecture at small
widths, 32 planes) on random inputs: forward, the NAS losses, backward, Adam. The layouts of the
weights (``--layouts``) are timed in the same run, alternating, with the same weights and inputs:
``contiguous``; ``channels_last_3d``, the Conv3d weights NDHWC (``TrainConfig.channels_last``,
on by default on the CPU); and, opt-in, ``channels_last``: the Conv3d weights and every 2D
convolution's (Conv2d and the slice networks) NHWC. That last one is not a training default:
with it, oneDNN's 1x1 weight-gradient kernel of torch 2.13's CPU build sometimes spins forever or
corrupts the heap (seen at small widths, bench/RESULTS.md). ``ratio`` is contiguous /
channels_last_3d, ``ratio_2d`` contiguous / channels_last.

    PYTHONPATH=.:python python bench/bench_cpu_train.py --json bench/results/cpu-train.json
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from typing import Dict, List

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402
from bench_train import make_batch, parse_size  # noqa: E402
from nassd.training.demo import DEMO_MODEL  # noqa: E402
from nassd.training.losses import NASLoss  # noqa: E402
from nassd.models import MVDNet  # noqa: E402
from nassd.models.inference import to_channels_last_2d, to_channels_last_3d  # noqa: E402

LAYOUTS = ("contiguous", "channels_last_3d", "channels_last")
DEFAULT_LAYOUTS = ("contiguous", "channels_last_3d")


def demo_model(layout: str) -> MVDNet:
    torch.manual_seed(0)
    kwargs = {k.split(".", 1)[1]: tuple(v) if isinstance(v, list) else v
              for k, v in DEMO_MODEL.items()}
    model = MVDNet(ops="fused", **kwargs).train()
    if layout != "contiguous":
        to_channels_last_3d(model)
    if layout == "channels_last":
        to_channels_last_2d(model)
    return model


def run(sizes, views: int, warmup: int, iters: int,
        layouts=DEFAULT_LAYOUTS) -> List[Dict]:
    rows = []
    for width, height, batch in sizes:
        steps = {}
        for layout in layouts:
            model = demo_model(layout)
            loss_fn = NASLoss(model.mindepth, model.num_planes, consistency=True, ops="fused")
            optimizer = torch.optim.Adam(model.parameters(), 1e-3)
            ref, src, K, T, depth, normal = make_batch(width, height, batch, views,
                                                       torch.device("cpu"),
                                                       planes=model.num_planes)

            def step(model=model, loss_fn=loss_fn, optimizer=optimizer,
                     batch=(ref, src, K, T, depth, normal)):
                ref, src, K, T, depth, normal = batch
                terms = loss_fn(model(ref, src, K, T), depth, normal, K)
                optimizer.zero_grad(set_to_none=True)
                terms["total"].backward()
                optimizer.step()

            for _ in range(warmup):
                step()
            steps[layout] = step
        times = {layout: [] for layout in steps}
        for _ in range(iters):  # alternating, so that a slow spell of the host hits both
            for layout, step in steps.items():
                start = time.perf_counter()
                step()
                times[layout].append((time.perf_counter() - start) * 1e3)
        medians = {k: statistics.median(v) for k, v in times.items()}
        row = {"size": f"{width}x{height}", "batch": batch, "views": views,
               **{f"{layout}_ms": medians[layout] for layout in layouts}}
        for key, layout in (("ratio", "channels_last_3d"), ("ratio_2d", "channels_last")):
            if "contiguous" in medians and layout in medians:
                row[key] = medians["contiguous"] / medians[layout]
        rows.append(row)
        print(f"{width}x{height} B={batch}: "
              + ", ".join(f"{layout} {medians[layout]:.1f} ms" for layout in layouts)
              + "".join(f"; {key} {row[key]:.2f}x" for key in ("ratio", "ratio_2d") if key in row),
              flush=True)
    return rows


def main(argv=None) -> List[Dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=parse_size, nargs="+",
                        default=[parse_size(s) for s in ("96x64:2", "128x96:2")],
                        help="WxH:B (default 96x64:2 128x96:2; the demo trains at 96x64)")
    parser.add_argument("--views", type=int, default=2, help="source views (the demo's 2)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--iters", type=int, default=7)
    parser.add_argument("--layouts", nargs="+", choices=LAYOUTS, default=list(DEFAULT_LAYOUTS),
                        help=f"weight layouts to time (default {' '.join(DEFAULT_LAYOUTS)})")
    parser.add_argument("--json", metavar="PATH", help="write the rows as JSON")
    args = parser.parse_args(argv)
    layouts = list(dict.fromkeys(args.layouts))
    rows = run(args.sizes, args.views, args.warmup, args.iters, layouts)
    if args.json:
        _timing.write_results(args.json, {
            "machine": f"{platform.machine()}, {torch.get_num_threads()} threads",
            "torch": torch.__version__, "commit": _timing.git_commit(),
            "command": "python " + " ".join(sys.argv)}, rows)
    return rows


if __name__ == "__main__":
    main()
