"""Benchmark of MVDNet inference: eager float32 / bfloat16 against the fast path, per stage.

Settings (``--settings SETTING:DTYPE``):

- ``eager``: the model as ``nassd evaluate`` runs it (fused ops, no gradients; ``bf16`` under
  ``torch.autocast``);
- ``fast``: :class:`nassd.models.inference.FastInference` — channels-last 3D and 2D convolutions
  and every stage compiled with ``torch.compile`` (what ``--fast`` turns on), in fp32 or bf16;
- ``fast-cl3d``: the fast path with only the 3D weights channels-last (what the 2D layout gives);
- ``fast-ncdhw``: the fast path without channels-last weights (to see what that layout gives);
- ``eager-cl``: the eager model with channels-last 3D and 2D weights, not compiled (what
  ``--fast`` does on the CPU).

Every setting runs on a model built with the same seed (or loaded from ``--checkpoint``) at
every size. CUDA: median of ``torch.cuda.Event`` times over ``--iters`` forwards after
``--warmup`` (compilation happens there), peak ``max_memory_allocated`` over the timed
forwards, and the median time of each stage (features, aggregation, context, nnet, other).
The depth of every setting is compared with eager fp32 at the same size: median and 99th
percentile of the relative difference, held to ``DEPTH_TOLERANCE`` of
``nassd/models/inference.py`` (``agrees``; ``status`` says ``depth differs`` otherwise).

    # GPU: the issue's sizes and settings
    PYTHONPATH=.:python python bench/bench_infer.py --device cuda --json bench/results/infer-h100.json
    # CPU: the eager model against --fast's CPU path (channels-last weights)
    PYTHONPATH=.:python python bench/bench_infer.py --device cpu --sizes 320x240:1 \\
        --settings eager-cl:fp32 --iters 3 --warmup 1 --json bench/results/infer-cpu.json
    # CPU smoke check at a tiny size and width (compile traced only):
    PYTHONPATH=.:python python bench/bench_infer.py --device cpu --tiny --sizes 32x32:1 \\
        --planes 8 --iters 1 --warmup 1 --compile-backend eager
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List, Optional

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402
from bench_train import (TINY, _free, _is_oom, make_batch, median_ms_and_peak,  # noqa: E402
                         parse_size)

from nassd.models import MVDNet  # noqa: E402
from nassd.models.inference import (DEPTH_TOLERANCE, FastInference, agrees,  # noqa: E402
                                    depth_agreement, format_stage_times)

SETTINGS = {"eager": dict(channels_last=False, compile=False),
            "fast": dict(channels_last=True, compile=True),
            "fast-cl3d": dict(channels_last=True, channels_last_2d=False, compile=True),
            "fast-ncdhw": dict(channels_last=False, compile=True),
            "eager-cl": dict(channels_last=True, compile=False)}
AMP = {"fp32": "none", "bf16": "bf16"}
DEFAULT_SETTINGS = ("eager:fp32", "eager:bf16", "fast:bf16", "fast-cl3d:bf16", "fast:fp32")
DEFAULT_SIZES = ("640x480:1", "1280x960:1")


def parse_setting(text: str):
    setting, _, dtype = text.partition(":")
    if setting not in SETTINGS or dtype not in AMP:
        raise argparse.ArgumentTypeError(f"setting must be SETTING:DTYPE with SETTING in "
                                         f"{sorted(SETTINGS)} and DTYPE in {sorted(AMP)}, "
                                         f"got {text!r}")
    return setting, dtype


def build_model(args, device: torch.device) -> torch.nn.Module:
    """The same weights for every setting: the checkpoint's, or a fixed seed's."""
    if args.checkpoint:
        from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint

        model, _ = model_from_checkpoint(load_checkpoint(args.checkpoint), ops="fused",
                                         path=args.checkpoint)
    else:
        torch.manual_seed(0)
        model = MVDNet(num_planes=args.planes, mindepth=0.5, ops="fused",
                       **(TINY if args.tiny else {}))
    return model.to(device).eval()


def run_one(setting: str, dtype: str, size, args, device: torch.device,
            baseline: Optional[torch.Tensor]) -> (Dict, Optional[torch.Tensor]):
    """One row, and the depth it computed (None on failure)."""
    width, height, batch = size
    row = dict(setting=setting, size=f"{width}x{height}", batch=batch, dtype=dtype, step_ms=None,
               peak_mb=None, status="ok", stages_ms=None, planes=args.planes, views=args.views)
    depth = None
    try:
        runner = FastInference(build_model(args, device), amp=AMP[dtype],
                               backend=args.compile_backend, time_stages=True, **SETTINGS[setting])
        ref, src, K, T, _, _ = make_batch(width, height, batch, args.views, device,
                                          planes=args.planes)
        outputs = []

        def forward():
            outputs[:] = [runner(ref, src, K, T)]

        row["step_ms"], row["peak_mb"] = median_ms_and_peak(
            forward, device, args.warmup, args.iters, after_warmup=runner.reset_stage_times)
        out = outputs[0]
        row["stages_ms"] = runner.stage_times(skip=0)
        if runner.fallback_reason:
            row["status"] = f"eager fallback: {runner.fallback_reason}"
        depth = out.final_depth.float()
        if baseline is not None:
            row.update(depth_agreement(depth, baseline))
            row["tolerance"] = list(DEPTH_TOLERANCE["fp32" if dtype == "fp32" else "bf16"])
            row["agrees"] = agrees(row, AMP[dtype])
            if not row["agrees"] and row["status"] == "ok":
                row["status"] = "depth differs"
    except (RuntimeError, torch.cuda.OutOfMemoryError) as exc:  # noqa: B014 (OOM subclasses)
        row["status"] = "oom" if _is_oom(exc) else \
            f"error: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
    finally:
        _free(device)
    return row, depth


def main(argv=None) -> List[Dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=parse_size, nargs="+",
                        default=[parse_size(s) for s in DEFAULT_SIZES],
                        help=f"WxH:B (default: {' '.join(DEFAULT_SIZES)})")
    parser.add_argument("--settings", type=parse_setting, nargs="+",
                        default=[parse_setting(s) for s in DEFAULT_SETTINGS],
                        help=f"SETTING:DTYPE (default: {' '.join(DEFAULT_SETTINGS)})")
    parser.add_argument("--planes", type=int, default=64)
    parser.add_argument("--views", type=int, default=1, help="source views per sample")
    parser.add_argument("--iters", type=int, default=10, help="timed forwards (median)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed forwards (compilation)")
    parser.add_argument("--compile-backend", default="inductor",
                        help="torch.compile backend of the fast settings (eager: trace only)")
    parser.add_argument("--checkpoint", help="a trained nassd checkpoint instead of seeded weights")
    parser.add_argument("--tiny", action="store_true", help="small widths (CPU smoke check)")
    parser.add_argument("--json", metavar="PATH", help="write facts and rows as JSON")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    facts = {"card": _timing.device_name(device), "torch": torch.__version__,
             "commit": _timing.git_commit(),
             "command": "python bench/bench_infer.py " + " ".join(
                 argv if argv is not None else sys.argv[1:])}
    print(f"MVDNet inference on {facts['card']}; torch {facts['torch']}; commit "
          f"{facts['commit']}; {args.views} source view(s), {args.planes} planes"
          f"{', tiny widths' if args.tiny else ''}", flush=True)
    settings = list(dict.fromkeys([("eager", "fp32")] + list(args.settings)))  # baseline first
    rows: List[Dict] = []
    for size in args.sizes:
        baseline = None
        for setting, dtype in settings:
            row, depth = run_one(setting, dtype, size, args, device, baseline)
            if (setting, dtype) == ("eager", "fp32"):
                baseline = depth
                if ("eager", "fp32") not in args.settings:
                    continue
            row.update(card=facts["card"], torch=facts["torch"], commit=facts["commit"],
                       command=facts["command"])
            rows.append(row)
            stages = format_stage_times(row["stages_ms"]) if row["stages_ms"] else "-"
            ms = "-" if row["step_ms"] is None else f"{row['step_ms']:.1f} ms"
            mb = "-" if row["peak_mb"] is None else f"{row['peak_mb']:.0f} MiB"
            print(f"  {setting}:{dtype} {row['size']}:{row['batch']}: {ms}, {mb}, depth "
                  f"rel. median {row.get('depth_rel_median', float('nan')):.2e} / p99 "
                  f"{row.get('depth_rel_p99', float('nan')):.2e}, {row['status']}\n"
                  f"    {stages}", flush=True)
            if args.json:
                _timing.write_results(args.json, facts, rows)
    return rows


if __name__ == "__main__":
    main()
