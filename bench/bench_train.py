"""Benchmark of one NAS training step (and inference) in the memory settings of the pipeline.

A training step is forward, all losses (L_z, L_n, L_c), backward and an Adam step of MVDNet on
random images with a small camera motion. Settings:

- ``authors``: ``ops="reference"`` without checkpointing (the original code's way);
- ``efficient``: fused ops + activation checkpointing + the efficient formulation
  (``MVDNet(efficient=True)``: split first convolutions, the 3D layer groups as lean autograd
  nodes, DESIGN.md Models);
- ``torch_best``: reference ops + ``torch.utils.checkpoint`` (plain PyTorch's best; with bf16);
- ``fused``: fused ops + the efficient formulation without checkpointing, what ``nassd train``
  runs on a GPU where the step fits without it (``nassd.training.memory_plan``).
Switches plain PyTorch has (``--cudnn-benchmark``, ``--channels-last``) apply to every row of a
run alike.

By default every size runs ``authors:fp32 efficient:fp32 efficient:bf16 torch_best:bf16``, and
640x480 ``torch_best:fp32`` too. ``authors`` is skipped (status ``skipped``) where its memory,
extrapolated from its 12979 MiB at 640x480 B=1 fp32 on an H100 (linear in pixels x batch),
would not fit the card: it would only wait for an out-of-memory error.

Each combination (setting, dtype) runs at each size; fp32 is plain float32, bf16 is
``torch.autocast(dtype=torch.bfloat16)``. CUDA: median of ``torch.cuda.Event`` step times after
warm-up, peak ``torch.cuda.max_memory_allocated`` over the timed steps (reset after warm-up);
an out-of-memory error is reported as ``oom`` and the memory freed before the next run. Ratios
are against ``authors`` fp32 at the same size in the same run. Every run is a flag away from
being skipped (``--sizes``, ``--combos``, ``--no-inference``); ``--json`` is rewritten after
every row, so a run cut short keeps what it measured.

    # GPU, everything (about 5 minutes on an H100):
    PYTHONPATH=.:python python bench/bench_train.py --device cuda --steps 3 --warmup 1 \
        --json bench/results/train-h100.json
    # one size, the memory-efficient setting only:
    PYTHONPATH=.:python python bench/bench_train.py --device cuda --sizes 1920x1080:1 \\
        --combos efficient:bf16
    # CPU smoke check at a tiny size and width:
    PYTHONPATH=.:python python bench/bench_train.py --device cpu --tiny --sizes 64x48:1 \\
        --planes 16 --steps 1 --warmup 1
"""
from __future__ import annotations

import argparse
import gc
import math
import os
import platform
import statistics
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402
from nassd.training.losses import NASLoss  # noqa: E402
from nassd.models import MVDNet  # noqa: E402
from nassd.models.inference import to_channels_last_3d  # noqa: E402

SETTINGS = {  # name: (ops, checkpoint, efficient formulation)
    "authors": ("reference", False, False),
    "efficient": ("fused", True, True),
    "torch_best": ("reference", True, False),
    "fused": ("fused", False, True),
}
DEFAULT_COMBOS = ("authors:fp32", "efficient:fp32", "efficient:bf16", "torch_best:bf16")
EXTRA_COMBOS = {(640, 480, 1): ("torch_best:fp32",)}  # added where the sizes are the defaults
DEFAULT_SIZES = ("320x240:3", "640x480:1", "1920x1080:1", "1920x1080:4", "3840x2160:1")
# authors fp32 at 640x480 B=1 on an H100 (MiB): its memory is linear in pixels x batch.
AUTHORS_MB_640x480 = 12979.0
DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
# Small widths for a CPU smoke check; the layer structure is the full one.
TINY = dict(feature_channels=8, feature_base=4, feature_blocks=(1, 1, 1, 1), volume_channels=8,
            context_widths=(8,) * 6, nnet_channels=8, nnet_widths=(8,) * 6)


def parse_size(text: str) -> Tuple[int, int, int]:
    """``WxH:B`` -> (W, H, B); B defaults to 1."""
    try:
        res, _, batch = text.partition(":")
        w, h = (int(v) for v in res.lower().split("x"))
        return w, h, int(batch or 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH or WxH:B, got {text!r}") from None


def parse_combo(text: str) -> Tuple[str, str]:
    setting, _, dtype = text.partition(":")
    if setting not in SETTINGS or dtype not in DTYPES:
        raise argparse.ArgumentTypeError(
            f"combo must be SETTING:DTYPE with SETTING in {sorted(SETTINGS)} and DTYPE in "
            f"{sorted(DTYPES)}, got {text!r}")
    return setting, dtype


def make_batch(width: int, height: int, batch: int, views: int, device, seed: int = 0,
               mindepth: float = 0.5, planes: int = 64):
    """Images, K (focal 0.9 W), a small motion per source view, ground-truth depth and normals."""
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand(batch, 3, height, width, generator=g)
    src = torch.rand(batch, views, 3, height, width, generator=g)
    K = torch.tensor([[0.9 * width, 0.0, (width - 1) / 2], [0.0, 0.9 * width, (height - 1) / 2],
                      [0.0, 0.0, 1.0]]).expand(batch, 3, 3).contiguous()
    T = torch.eye(4).repeat(batch, views, 1, 1)
    a = 0.02
    T[:, :, :3, :3] = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0],
                                    [-math.sin(a), 0.0, math.cos(a)]])
    T[:, :, :3, 3] = torch.tensor([0.1, 0.01, 0.02])
    depth = mindepth + (planes - 1) * mindepth * torch.rand(batch, 1, height, width, generator=g)
    normal = torch.nn.functional.normalize(torch.randn(batch, 3, height, width, generator=g), dim=1)
    return [t.to(device) for t in (ref, src, K, T, depth, normal)]


class Timer:
    """Milliseconds of a region: CUDA events on a GPU, perf_counter on the CPU."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"

    def __enter__(self):
        if self.cuda:
            self.start, self.stop = (torch.cuda.Event(enable_timing=True),
                                     torch.cuda.Event(enable_timing=True))
            self.start.record()
        else:
            self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.cuda:
            self.stop.record()
            self.stop.synchronize()
            self.ms = self.start.elapsed_time(self.stop)
        else:
            self.ms = 1e3 * (time.perf_counter() - self.t0)


def median_ms_and_peak(fn, device: torch.device, warmup: int, iters: int,
                       after_warmup=None) -> Tuple[float, Optional[float]]:
    """Median milliseconds of ``iters`` calls of ``fn`` after ``warmup`` untimed ones, and the
    peak MiB allocated during the timed calls (CUDA; None on the CPU). ``after_warmup`` runs
    between the two (e.g. to reset counters the warm-up filled)."""
    for _ in range(warmup):
        fn()
    if after_warmup is not None:
        after_warmup()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(iters):
        with Timer(device) as t:
            fn()
        times.append(t.ms)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    return statistics.median(times), peak


def _is_oom(exc: BaseException) -> bool:
    oom = getattr(torch, "OutOfMemoryError", None) or torch.cuda.OutOfMemoryError
    return isinstance(exc, oom) or "out of memory" in str(exc).lower()


def _free(device: torch.device) -> Optional[float]:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        return torch.cuda.mem_get_info(device)[0] / 2**20
    return None


def authors_would_not_fit(setting: str, dtype_name: str, size: Tuple[int, int, int], args,
                          device: torch.device) -> Optional[str]:
    """Why ``authors`` is skipped at ``size`` (None: it runs), from its 640x480 memory."""
    if setting != "authors" or device.type != "cuda" or args.tiny:
        return None
    width, height, batch = size
    need = AUTHORS_MB_640x480 * width * height * batch / (640 * 480) * args.planes / 64
    need *= 0.6 if dtype_name != "fp32" else 1.0
    have = torch.cuda.get_device_properties(device).total_memory / 2**20
    if need < 0.9 * have:
        return None
    return f"skipped (needs ~{need / 1024:.0f} GiB, the card has {have / 1024:.0f})"


def run_one(setting: str, dtype_name: str, size: Tuple[int, int, int], args,
            device: torch.device, inference: bool = False) -> Dict:
    """One row: median step (or inference) time and peak memory, or the failure's status."""
    ops, checkpoint, efficient = SETTINGS[setting]
    width, height, batch = size
    row = dict(setting=("infer-" if inference else "") + setting, size=f"{width}x{height}",
               batch=batch, dtype=dtype_name, step_ms=None, peak_mb=None, status="ok",
               ops=ops, checkpoint=checkpoint and not inference, efficient=efficient,
               views=args.views, planes=args.planes)
    skip = None if inference else authors_would_not_fit(setting, dtype_name, size, args, device)
    if skip:
        row["status"] = skip
        return row
    state = {}
    try:
        torch.manual_seed(0)
        widths = TINY if args.tiny else {}
        model = MVDNet(num_planes=args.planes, mindepth=0.5, ops=ops, checkpoint=checkpoint,
                       efficient=efficient, **widths).to(device)
        if args.channels_last:
            to_channels_last_3d(model)
        loss_fn = NASLoss(0.5, args.planes, consistency=True, ops=ops)
        optim = torch.optim.Adam(model.parameters(), lr=2e-4)
        state.update(model=model, optim=optim)
        ref, src, K, T, depth, normal = make_batch(width, height, batch, args.views, device,
                                                   planes=args.planes)
        amp = DTYPES[dtype_name]

        def step():
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                if inference:
                    with torch.no_grad():
                        model(ref, src, K, T)
                    return
                terms = loss_fn(model(ref, src, K, T), depth, normal, K)
            optim.zero_grad(set_to_none=True)
            terms["total"].backward()
            optim.step()

        model.train(not inference)
        row["step_ms"], row["peak_mb"] = median_ms_and_peak(step, device, args.warmup, args.steps)
    except (RuntimeError, torch.cuda.OutOfMemoryError) as exc:  # noqa: B014 (OOM subclasses)
        if not _is_oom(exc):
            row["status"] = f"error: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
        else:
            row["status"] = "oom"
    finally:
        state.clear()
        free = _free(device)
        if row["status"] == "oom" and free is not None:
            row["status"] = f"oom (free after: {free:.0f} MiB)"
    return row


def combos_at(size: Tuple[int, int, int], args) -> List[Tuple[str, str]]:
    """The (setting, dtype) pairs run at ``size``: ``--combos``, else the defaults."""
    if args.combos:
        return list(args.combos)
    extra = EXTRA_COMBOS.get(size, ()) if not args.sizes else ()
    return [parse_combo(c) for c in DEFAULT_COMBOS + tuple(extra)]


def card_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"


def format_rows(rows: Sequence[Dict]) -> str:
    """A table with the time and memory ratio against authors/fp32 at the same size/batch."""
    base = {(r["size"], r["batch"], r["setting"].startswith("infer-")): r for r in rows
            if r["setting"] in ("authors", "infer-authors") and r["dtype"] == "fp32"
            and r["status"] == "ok"}
    head = ["setting", "size", "batch", "dtype", "step_ms", "peak_mb", "speedup", "mem_ratio",
            "status"]
    table = [head]
    for r in rows:
        b = base.get((r["size"], r["batch"], r["setting"].startswith("infer-")))
        speed = (b["step_ms"] / r["step_ms"]) if b and r["step_ms"] else None
        mem = (b["peak_mb"] / r["peak_mb"]) if b and b["peak_mb"] and r["peak_mb"] else None
        vals = dict(r, speedup=speed, mem_ratio=mem, status=r["status"][:60])
        table.append([f"{vals[h]:.2f}" if isinstance(vals[h], float) else
                      ("-" if vals[h] is None else str(vals[h])) for h in head])
    widths = [max(len(line[i]) for line in table) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths)) for line in table)


def main(argv=None) -> List[Dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=parse_size, nargs="+",
                        help=f"WxH:B training sizes (default: {' '.join(DEFAULT_SIZES)})")
    parser.add_argument("--combos", type=parse_combo, nargs="+",
                        help=f"SETTING:DTYPE (default: {' '.join(DEFAULT_COMBOS)}; with the "
                             f"default sizes also torch_best:fp32 at 640x480)")
    parser.add_argument("--cudnn-benchmark", action="store_true",
                        help="torch.backends.cudnn.benchmark = True (for every row)")
    parser.add_argument("--channels-last", action="store_true",
                        help="Conv3d weights channels-last, as TrainConfig.channels_last (for "
                             "every row)")
    parser.add_argument("--no-train", action="store_true", help="skip the training steps")
    parser.add_argument("--no-inference", action="store_true", help="skip the inference runs")
    parser.add_argument("--inference-size", type=parse_size, default=parse_size("640x480:1"))
    parser.add_argument("--planes", type=int, default=64)
    parser.add_argument("--views", type=int, default=1, help="source views per sample")
    parser.add_argument("--steps", type=int, default=5, help="timed steps (median reported)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--tiny", action="store_true", help="small widths (CPU smoke check)")
    parser.add_argument("--json", metavar="PATH", help="write the rows as JSON")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    torch.backends.cudnn.benchmark = args.cudnn_benchmark
    card = card_name(device)
    facts = {"card": card, "torch": torch.__version__, "commit": _timing.git_commit(),
             "command": "python bench/bench_train.py " + " ".join(
                 argv if argv is not None else sys.argv[1:]),
             "cudnn_benchmark": args.cudnn_benchmark, "channels_last": args.channels_last}
    print(f"NAS training step on {card}; torch {torch.__version__}; commit {facts['commit']}; "
          f"{args.views} source view(s), {args.planes} planes{', tiny widths' if args.tiny else ''}"
          f"{', cudnn.benchmark' if args.cudnn_benchmark else ''}"
          f"{', channels-last 3D weights' if args.channels_last else ''}", flush=True)
    jobs = [] if args.no_train else [(s, d, size, False) for size in (args.sizes or [
        parse_size(t) for t in DEFAULT_SIZES]) for s, d in combos_at(size, args)]
    if not args.no_inference:
        # Without gradients checkpointing does nothing: one inference run per (ops, formulation,
        # dtype).
        seen = set()
        for s, d in args.combos or [parse_combo(c) for c in DEFAULT_COMBOS]:
            key = (SETTINGS[s][0], SETTINGS[s][2], d)
            if key not in seen:
                seen.add(key)
                jobs.append((s, d, args.inference_size, True))
    rows: List[Dict] = []
    for setting, dtype_name, size, inference in jobs:
        row = run_one(setting, dtype_name, size, args, device, inference)
        row.update(card=card, torch=torch.__version__, commit=facts["commit"])
        rows.append(row)
        print(f"  {row['setting']} {row['size']}:{row['batch']} {dtype_name}: "
              f"{row['step_ms'] if row['step_ms'] is None else round(row['step_ms'], 1)} ms, "
              f"{row['peak_mb'] if row['peak_mb'] is None else round(row['peak_mb'])} MiB, "
              f"{row['status']}", file=sys.stderr, flush=True)
        if args.json:
            _timing.write_results(args.json, facts, rows)
    print(format_rows(rows))
    return rows


if __name__ == "__main__":
    main()
