"""Where the memory of one NAS training step goes: bytes kept for backward per model part, and peaks.

For each setting of ``bench_train.py`` (authors, efficient, torch_best) and dtype, one step
(forward, the NAS losses, backward) of MVDNet is run and three things are counted per part of
the model (features, aggregation, context, nnet, the soft-argmin and loss in ``mvdnet``):

- ``saved``: bytes autograd keeps for backward (``torch.autograd.graph.saved_tensors_hooks``;
  each storage once, parameters left out). Under checkpointing a segment's inner tensors are not
  saved, its inputs are;
- ``held``: bytes of the tensors a part allocated that are still alive when the forward ends
  (saved tensors, checkpoint inputs and outputs alike): what the backward starts with;
- the peak of live tensor bytes over the step (a ``TorchDispatchMode`` following every storage
  the step allocates, through weak references), in forward and in backward, with the part
  running at each peak. The fused ``slice_net``'s chunks, made and freed inside the op, count
  on top of what is live after it (``nassd.training.memory_plan.op_working_set``);
- the floating-point operations of the step by part and phase (``torch.utils.flop_counter``'s
  formulas: convolutions, their backwards, matrix products; 2 per multiply-add), recomputations
  included: the arithmetic a card has to do, against which a measured step time is read. The
  fused ``slice_net`` op (the context network and NNet's head under ``ops="fused"``) does its
  convolutions inside its kernels: its formula is here (:func:`slice_net_flops`);
- with ``--time-steps N``, the time of a real step by part (:class:`PartTimer`), the last of N,
  and each part's achieved TFLOP/s against the count above.
- with ``--cpu-allocations`` (CPU), the CPU allocator's peak over one real step and the ops
  running at it (``cpu_allocations.py``): the same question on the CPU, at sizes that fit;
- with ``--cuda-history N`` (CUDA), the blocks the caching allocator holds at the step's real
  peak, by the line that allocated them (``cuda_history.py``): what the dispatcher-level count
  does not see (cuDNN workspaces, op kernels' temporaries) gets a name.

Parameters, their gradients' first allocation aside, and the inputs are not counted (they are
allocated before the step). On the CPU the step runs on fake tensors (``FakeTensorMode``: shapes
and dtypes, no data, no arithmetic), so any resolution is probed in seconds; bf16 is CPU
autocast. On CUDA it runs for real and ``torch.cuda.max_memory_allocated`` is printed too
(allocator overhead and cuDNN workspaces included).

    # CPU, the settings at 640x480 and 1920x1080, B=1, bf16:
    PYTHONPATH=.:python python bench/probe_memory.py --sizes 640x480:1 1920x1080:1 \\
        --combos efficient:bf16 torch_best:bf16
    # GPU, measured, and the time of a step by part (the last of 3 real steps):
    PYTHONPATH=.:python python bench/probe_memory.py --device cuda --sizes 1920x1080:1 \\
        --time-steps 3 --cuda-history 15
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections import defaultdict
from typing import Callable, Dict, List, Optional, Sequence

import torch
from torch.utils._pytree import tree_leaves
from torch.utils.flop_counter import flop_registry

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_train import (DTYPES, SETTINGS, TINY, make_batch, parse_combo,  # noqa: E402
                         parse_size)
from _timing import git_commit  # noqa: E402
from cpu_allocations import CpuAllocations  # noqa: E402
from cuda_history import AllocatorHistory, by_site, peak_of_trace  # noqa: E402
from nassd.training.losses import NASLoss  # noqa: E402
from nassd.training.memory_plan import LiveStorages, no_value_checks  # noqa: E402
from nassd.models import MVDNet  # noqa: E402

PARTS = ("features", "aggregation", "context", "nnet")
MB = 2.0 ** 20


def slice_net_flops(volume, weights, *args, out_val=None, **kwargs) -> int:
    """``nassd::slice_net``: each slice through the 3x3 layers, 2 x 9 x Cin x Cout per pixel."""
    B, _, S, H, W = volume.shape
    return sum(2 * 9 * B * S * H * W * int(w.shape[0]) * int(w.shape[1]) for w in weights)


def slice_net_backward_flops(grad, volume, weights, *args, out_val=None, **kwargs) -> int:
    """``nassd::_slice_net_backward``: the forward again, then input and weight gradients."""
    return 3 * slice_net_flops(volume, weights)


NASSD_FLOPS = {"nassd::slice_net": slice_net_flops,
               "nassd::_slice_net_backward": slice_net_backward_flops}


def flop_formula(func):
    """The FLOP count of an op's call (``torch.utils.flop_counter``'s, or ours), or None."""
    packet = func._overloadpacket
    return flop_registry.get(packet) or NASSD_FLOPS.get(packet._qualified_op_name)


class PartTracker:
    """The name of the model part running now, from forward hooks on every module of each part.

    Every module is hooked, not only the part's top: a checkpoint's recomputation in backward
    calls the inner modules alone. Outside any part the name is ``mvdnet`` in the forward
    (soft-argmin, loss) and ``backward`` in the backward (gradients of autograd's own) until the
    backward reaches a part's outputs: a hook on their autograd nodes names the part from there
    on, so that a custom node's backward (which runs no module hook) is named by its part (a
    part's own recomputations nest inside).
    """

    def __init__(self, model: MVDNet):
        self.stack = ["mvdnet"]
        self.handles = []
        self.on_switch: Optional[Callable[[], None]] = None  # called after every change
        for qualified, module in model.named_modules():
            name = qualified.split(".")[0]
            if name in PARTS:
                self.handles.append(module.register_forward_pre_hook(self._enter(name)))
                self.handles.append(module.register_forward_hook(self._leave, always_call=True))
                if qualified == name:
                    self.handles.append(module.register_forward_hook(self._outputs(name)))

    def _outputs(self, name: str):
        def hook(module, args, output) -> None:
            for t in tree_leaves(output):
                if isinstance(t, torch.Tensor) and t.grad_fn is not None:
                    t.grad_fn.register_prehook(self._backward_enters(name))
        return hook

    def _backward_enters(self, name: str):
        def hook(grad_outputs):
            # A checkpoint's recomputation may stop early (inside a module, whose exit hook then
            # never runs), so the stack restarts here.
            self.stack[:] = [name]
            self._switched()
        return hook

    def _enter(self, name: str):
        def hook(module, args) -> None:
            self.stack.append(name)
            self._switched()
        return hook

    def _leave(self, module, args, output) -> None:
        self.stack.pop()
        self._switched()

    def _switched(self) -> None:
        if self.on_switch is not None:
            self.on_switch()

    @property
    def now(self) -> str:
        return self.stack[-1]

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


class LiveTensors(LiveStorages):
    """The live storages of the step (``nassd.training.memory_plan.LiveStorages``), each tagged with the
    part that made it and the op, and the peak per phase (forward, then backward) with the
    live bytes by part and the largest tensors at it.
    """

    def __init__(self, parts: PartTracker, existing: Sequence[torch.Tensor] = ()):
        super().__init__(existing)
        self.parts, self.phase = parts, "forward"
        self.peaks = defaultdict(lambda: (0, ""))  # phase -> (bytes, part at the peak)
        self.at_peak: Dict[str, Dict[str, int]] = {}  # phase -> live bytes by allocating part
        self.largest_at_peak: Dict[str, List[tuple]] = {}  # phase -> [(bytes, part, what)]
        self.flops = defaultdict(lambda: defaultdict(int))  # phase -> part -> FLOP

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = super().__torch_dispatch__(func, types, args, kwargs)
        count = flop_formula(func)
        if count is not None:
            self.flops[self.phase][self.parts.now] += count(*args, **(kwargs or {}), out_val=out)
        return out

    def start_backward(self) -> None:
        self.phase, self.peak = "backward", 0

    def tag(self, func, tensor):
        return self.parts.now, f"{func.__name__} {tuple(tensor.shape)} {str(tensor.dtype)[6:]}"

    def on_peak(self) -> None:
        working, op = self.transient  # the fused slice_net's chunks, inside the op
        self.peaks[self.phase] = (self.bytes + working, self.parts.now)
        self.at_peak[self.phase] = self._by_part()
        largest = [(n, part, what) for _, n, (part, what) in self.live.values()]
        if working:
            self.at_peak[self.phase][self.parts.now] += working
            largest.append((working, self.parts.now, f"{op} working set (inside the op)"))
        self.largest_at_peak[self.phase] = sorted(largest, reverse=True)[:12]

    def held_by_part(self) -> Dict[str, int]:
        self.update()
        return self._by_part()

    def _by_part(self) -> Dict[str, int]:
        held = defaultdict(int)
        for _, n, (part, _) in self.live.values():
            held[part] += n
        return held


class PartTimer:
    """The step's time by phase and part: a mark (a CUDA event, or the clock on the CPU) at
    every change of :class:`PartTracker`'s running part; each interval goes to the part that
    ran in it. Events cost no synchronisation, so on CUDA the step runs as it would unhooked."""

    def __init__(self, parts: PartTracker, device: torch.device):
        self.parts, self.cuda = parts, device.type == "cuda"
        self.phase = "forward"
        self.marks: List[tuple] = []  # (event or seconds, phase, part)
        parts.on_switch = self.mark

    def _now(self):
        if not self.cuda:
            return time.perf_counter()
        event = torch.cuda.Event(enable_timing=True)
        event.record()
        return event

    def mark(self) -> None:
        where = (self.phase, self.parts.now)
        if not self.marks or self.marks[-1][1:] != where:
            self.marks.append((self._now(), *where))

    def start_backward(self) -> None:
        self.phase = "backward"
        self.mark()

    def finish(self) -> Dict[str, Dict[str, float]]:
        """Milliseconds by phase and part."""
        end = self._now()
        if self.cuda:
            end.synchronize()
        ms: Dict[str, Dict[str, float]] = defaultdict(lambda: defaultdict(float))
        for (t, phase, part), (nxt, *_) in zip(self.marks, self.marks[1:] + [(end,)]):
            ms[phase][part] += t.elapsed_time(nxt) if self.cuda else 1e3 * (nxt - t)
        self.parts.on_switch = None
        return {phase: dict(by_part) for phase, by_part in ms.items()}


def _real_setup(setting: str, size, args):
    """(model, loss, batch) of ``setting`` at ``size`` on ``args.device``, real tensors."""
    ops, checkpoint, efficient = SETTINGS[setting]
    width, height, batch = size
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = MVDNet(num_planes=args.planes, mindepth=0.5, ops=ops, checkpoint=checkpoint,
                   efficient=efficient, **(TINY if args.tiny else {})).to(device).train()
    loss_fn = NASLoss(0.5, args.planes, consistency=True, ops=ops)
    return model, loss_fn, make_batch(width, height, batch, args.views, device, planes=args.planes)


def cpu_allocations(setting: str, dtype_name: str, size, args) -> Dict:
    """The CPU allocator's peak over one real step (forward, losses, backward) of ``setting``
    and the ops running at it (``cpu_allocations.py``): the probe's count plus what C++
    kernels allocate inside themselves."""
    model, loss_fn, (ref, src, K, T, depth, normal) = _real_setup(setting, size, args)
    amp = DTYPES[dtype_name]
    with CpuAllocations() as allocations:
        with torch.autocast("cpu", dtype=amp, enabled=amp is not None):
            terms = loss_fn(model(ref, src, K, T), depth, normal, K)
        terms["total"].backward()
    return dict(peak_mb=allocations.peak_bytes / MB, ops_at_peak=allocations.ops_at_peak[:6])


def time_parts(setting: str, dtype_name: str, size, args) -> Dict[str, Dict[str, float]]:
    """Milliseconds by phase and part of the last of ``args.time_steps`` real steps (forward,
    losses, backward; no optimizer) of ``setting`` on ``args.device``, the others warming up."""
    device = torch.device(args.device)
    model, loss_fn, (ref, src, K, T, depth, normal) = _real_setup(setting, size, args)
    amp = DTYPES[dtype_name]
    ms = {}
    for _ in range(args.time_steps):
        model.zero_grad(set_to_none=True)
        parts = PartTracker(model)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        timer = PartTimer(parts, device)
        timer.mark()
        with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            terms = loss_fn(model(ref, src, K, T), depth, normal, K)
        parts.stack[0] = "backward"
        timer.start_backward()
        terms["total"].backward()
        ms = timer.finish()
        parts.remove()
    return ms


def probe(setting: str, dtype_name: str, size, args) -> Dict:
    """One step of ``setting`` at ``size``; bytes per part and peaks (see the module doc)."""
    ops, checkpoint, efficient = SETTINGS[setting]
    width, height, batch = size
    device = torch.device(args.device)
    fake = device.type == "cpu"
    amp = DTYPES[dtype_name]
    with contextlib.ExitStack() as stack:
        if fake:
            from torch._subclasses.fake_tensor import FakeTensorMode
            stack.enter_context(FakeTensorMode(allow_non_fake_inputs=True))
            # Fake tensors have no values to check (finite pose, invertible K): the checks
            # are skipped as under torch.compile.
            stack.enter_context(no_value_checks())
        torch.manual_seed(0)
        model = MVDNet(num_planes=args.planes, mindepth=0.5, ops=ops, checkpoint=checkpoint,
                       efficient=efficient, **(TINY if args.tiny else {}))
        model = (model if fake else model.to(device)).train()
        loss_fn = NASLoss(0.5, args.planes, consistency=True, ops=ops)
        ref, src, K, T, depth, normal = make_batch(width, height, batch, args.views, device,
                                                   planes=args.planes)
        params = {p.untyped_storage()._cdata for p in model.parameters()}
        parts = PartTracker(model)
        saved, seen = defaultdict(int), set()

        def pack(t):
            key = t.untyped_storage()._cdata
            if key not in params and key not in seen:
                seen.add(key)
                saved[parts.now] += t.untyped_storage().nbytes()
            return t

        if device.type == "cuda":
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
            if args.cuda_history:
                history = stack.enter_context(AllocatorHistory(device))
        live = stack.enter_context(LiveTensors(parts, (ref, src, K, T, depth, normal)))
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                terms = loss_fn(model(ref, src, K, T), depth, normal, K)
        held = live.held_by_part()
        live.start_backward()
        parts.stack[0] = "backward"
        terms["total"].backward()
        parts.remove()
        if device.type == "cuda":
            base_peak = torch.cuda.max_memory_allocated(device) - base
    row = dict(setting=setting, size=f"{width}x{height}", batch=batch, dtype=dtype_name,
               fake=fake, saved_mb={k: v / MB for k, v in saved.items()},
               held_mb={k: v / MB for k, v in held.items()},
               peak_forward_mb=live.peaks["forward"][0] / MB,
               peak_forward_at=live.peaks["forward"][1],
               peak_backward_mb=live.peaks["backward"][0] / MB,
               peak_backward_at=live.peaks["backward"][1],
               at_peak_forward_mb={k: v / MB for k, v in live.at_peak["forward"].items()},
               at_peak_backward_mb={k: v / MB for k, v in live.at_peak["backward"].items()},
               tflop={phase: {part: n / 1e12 for part, n in by_part.items()}
                      for phase, by_part in live.flops.items()},
               largest_at_peak={phase: [(n / MB, part, what) for n, part, what in rows]
                                for phase, rows in live.largest_at_peak.items()})
    row["peak_mb"] = max(row["peak_forward_mb"], row["peak_backward_mb"])
    if device.type == "cuda":
        row["cuda_max_allocated_mb"] = base_peak / MB
        if args.cuda_history:
            peak, alive = peak_of_trace(history.trace)
            row["cuda_history"] = dict(peak_mb=peak / MB, blocks=len(alive),
                                       sites=by_site(alive, args.cuda_history))
    return row


def format_row(row: Dict, largest: int = 0) -> str:
    names = [p for p in PARTS + ("mvdnet", "backward")
             if any(p in row[c] for c in ("saved_mb", "held_mb", "at_peak_backward_mb"))]
    columns = ("saved_mb", "held_mb", "at_peak_forward_mb", "at_peak_backward_mb")
    lines = [f"{row['setting']} {row['size']}:{row['batch']} {row['dtype']}"
             f"{' (fake tensors)' if row['fake'] else ''}; MiB allocated by each part that are",
             "  part          saved for bw   held after fw   live at fw peak   live at bw peak"]
    for p in names + ["total"]:
        vals = [sum(row[c].values()) if p == "total" else row[c].get(p, 0.0) for c in columns]
        lines.append(f"  {p:<12} {vals[0]:>13.0f} {vals[1]:>15.0f} {vals[2]:>17.0f} "
                     f"{vals[3]:>17.0f}")
    lines.append(f"  peak of live tensors: forward {row['peak_forward_mb']:.0f} MiB (in "
                 f"{row['peak_forward_at']}), backward {row['peak_backward_mb']:.0f} MiB (in "
                 f"{row['peak_backward_at']})")
    tflop = {phase: sum(by_part.values()) for phase, by_part in row["tflop"].items()}
    by_part = defaultdict(float)
    for part_flops in row["tflop"].values():
        for part, n in part_flops.items():
            by_part[part] += n
    lines.append(f"  TFLOP (2 per multiply-add, recomputation included): forward "
                 f"{tflop.get('forward', 0):.2f}, backward {tflop.get('backward', 0):.2f}; by part: "
                 + ", ".join(f"{p} {n:.2f}" for p, n in sorted(by_part.items(), key=lambda kv: -kv[1])))
    if "ms" in row:
        lines.append("  time of one step by part, ms (TFLOP/s from the count above):")
        for phase in ("forward", "backward"):
            by_part = row["ms"].get(phase, {})
            flops = row["tflop"].get(phase, {})
            cells = [f"{p} {ms:.1f}" + (f" ({flops[p] / ms * 1e3:.3g})" if flops.get(p) and ms > 0
                                         else "")
                     for p, ms in sorted(by_part.items(), key=lambda kv: -kv[1])]
            lines.append(f"    {phase} {sum(by_part.values()):.1f}: " + ", ".join(cells))
    if largest:
        for phase in ("forward", "backward"):
            lines.append(f"  largest tensors live at the {phase} peak (MiB, part, the op that made it):")
            lines += [f"    {n:>8.0f}  {part:<12} {what}"
                      for n, part, what in row["largest_at_peak"].get(phase, [])[:largest]]
    if "cpu_allocations" in row:
        real = row["cpu_allocations"]
        lines.append(f"  the CPU allocator over a real step: peak {real['peak_mb']:.0f} MiB, in "
                     + " < ".join(real["ops_at_peak"]))
    if "cuda_max_allocated_mb" in row:
        lines.append(f"  torch.cuda.max_memory_allocated: {row['cuda_max_allocated_mb']:.0f} MiB")
    if "cuda_history" in row:
        history = row["cuda_history"]
        lines.append(f"  the allocator's history: peak {history['peak_mb']:.0f} MiB, "
                     f"{history['blocks']} blocks alive then; by the line that allocated them "
                     "(MiB, blocks):")
        lines += [f"    {mb:>8.0f} {n:>5}  {where}" for mb, n, where in history["sites"]]
    return "\n".join(lines)


def main(argv=None) -> List[Dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--device", default="cpu", help="cpu (fake tensors) or cuda (measured)")
    parser.add_argument("--sizes", type=parse_size, nargs="+",
                        default=[parse_size(s) for s in ("640x480:1", "1920x1080:1")])
    parser.add_argument("--combos", type=parse_combo, nargs="+",
                        default=[parse_combo(c) for c in ("efficient:bf16", "torch_best:bf16")])
    parser.add_argument("--planes", type=int, default=64)
    parser.add_argument("--views", type=int, default=1)
    parser.add_argument("--tiny", action="store_true", help="small widths (tests)")
    parser.add_argument("--largest", type=int, default=0, metavar="N",
                        help="also list the N largest tensors live at each peak")
    parser.add_argument("--time-steps", type=int, default=0, metavar="N",
                        help="also run N real steps on --device and give the last one's time by "
                             "part (CUDA events; on the CPU the clock, at sizes that fit)")
    parser.add_argument("--cuda-history", type=int, default=0, metavar="N",
                        help="on CUDA, replay the allocator's history of the step and list the "
                             "N largest allocating sites of the blocks alive at its peak "
                             "(cuDNN workspaces and kernel temporaries included)")
    parser.add_argument("--cpu-allocations", action="store_true",
                        help="on the CPU, also run one real step (at a size that fits) and give "
                             "the CPU allocator's peak and the ops at it (kernels' temporaries "
                             "included)")
    parser.add_argument("--json", metavar="PATH", help="write the rows as JSON")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    if args.cuda_history and not args.device.startswith("cuda"):
        parser.error("--cuda-history needs --device cuda (the CPU run has no allocator history)")
    if args.cpu_allocations and args.device != "cpu":
        parser.error("--cpu-allocations needs --device cpu (on CUDA, --cuda-history)")
    rows = []
    for size in args.sizes:
        for setting, dtype_name in args.combos:
            row = probe(setting, dtype_name, size, args)
            row.update(torch=torch.__version__, planes=args.planes, views=args.views)
            if args.cpu_allocations:
                row["cpu_allocations"] = cpu_allocations(setting, dtype_name, size, args)
            if args.time_steps > 0:
                row["ms"] = time_parts(setting, dtype_name, size, args)
                if args.device.startswith("cuda"):
                    row["card"] = torch.cuda.get_device_name()
            rows.append(row)
            print(format_row(row, args.largest), flush=True)
    if args.json:
        tmp = f"{args.json}.tmp"
        with open(tmp, "w") as f:
            json.dump({"facts": {"torch": torch.__version__, "device": args.device,
                                 "commit": git_commit(), "command": " ".join(sys.argv)},
                       "rows": rows}, f, indent=1)
        os.replace(tmp, args.json)
    return rows


if __name__ == "__main__":
    main()
