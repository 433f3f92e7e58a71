"""Fast inference: bf16 autocast, channels-last 3D convolutions and ``torch.compile`` per stage.

:class:`FastInference` wraps a trained :class:`~nassd.models.MVDNet` or
:class:`~nassd.models.NASModel` for evaluation without gradients. It computes the same function
as the eager model (the same weights, ops and soft-argmin); what changes is how:

- ``amp="bf16"``: the model runs under ``torch.autocast(bfloat16)``; the ops keep their own
  policy (cameras, soft-argmin and losses in float32).
- ``channels_last``: the 3D convolution weights are stored channels-last (NDHWC), so cuDNN picks
  its channels-last kernels and the aggregation's activations stay in that layout; with
  ``channels_last_2d`` (the same by default) the 2D ones too (NHWC: the features, and the slice
  networks of the context stage and NNet, whose slices ``slice_net`` then folds NHWC).
- ``compile``: every stage's ``forward`` (features, aggregation, context, NNet, consistency) is
  compiled with ``torch.compile`` (the nassd ops have fake kernels, so they are traced as
  opaque calls). Stages, not the whole model, are compiled so that each can be timed; CUDA
  graphs are not used: a stage runs several times per forward (the features once per view),
  and a graph replay would overwrite the outputs of the previous call.

If compiling fails on the first call (no compiler backend, an unsupported construct), the
wrapper warns once and falls back to the eager stages for good.

Stage times: with ``time_stages=True`` every stage call is bracketed by CUDA events (GPU) or
``perf_counter`` (CPU); :meth:`FastInference.stage_times` gives milliseconds per forward,
the median over the timed forwards, with ``"other"`` the rest (soft-argmin, averaging, checks).
"""
from __future__ import annotations

import statistics
import time
import warnings
from typing import Dict, List, Optional

import torch
import torch.nn as nn

from nassd.runtime.precision import autocast
from nassd.models.backend import SliceNet
from nassd.models.mvdnet import MVDNetOutput

AMP_CHOICES = ("none", "bf16", "fp16")
STAGES = ("features", "aggregation", "context", "nnet", "consistency")


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch with every tensor moved to ``device``."""
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def run_model(model, batch: dict, amp: str = "none", return_probability: bool = False):
    """The model's output on a collated batch (already on the model's device), no gradients."""
    device = batch["ref_image"].device
    with torch.no_grad(), autocast(device, amp):
        return model(batch["ref_image"], batch["src_images"], batch["K"], batch["src_T_ref"],
                     return_probability=return_probability)


# Depth agreement with the eager float32 model that the fast paths are held to: relative depth
# difference |z - z_fp32| / z_fp32 over the pixels, (median, 99th percentile). bfloat16 keeps
# 8 bits of mantissa in the convolutions, which moves the soft-argmin's expectation by a few
# tenths of a percent where the distribution is peaked and more where it is flat.
DEPTH_TOLERANCE = {"fp32": (1e-3, 1e-2), "bf16": (2e-2, 2e-1)}


def _stage_modules(model: nn.Module) -> Dict[str, nn.Module]:
    """The stages of an MVDNet or NASModel that exist (NNet and consistency are optional)."""
    mvdnet = getattr(model, "mvdnet", model)
    found = {"features": mvdnet.features, "aggregation": mvdnet.aggregation,
             "context": mvdnet.context, "nnet": mvdnet.nnet,
             "consistency": getattr(model, "consistency", None)}
    return {name: m for name, m in found.items() if m is not None}


def to_channels_last_3d(model: nn.Module) -> int:
    """Store every Conv3d weight channels-last (NDHWC); returns how many were converted."""
    count = 0
    for m in model.modules():
        if isinstance(m, nn.Conv3d):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)
            count += 1
    return count


def to_channels_last_2d(model: nn.Module) -> int:
    """Store every 2D convolution weight channels-last (NHWC); returns how many were converted.

    That is every Conv2d and every layer of a :class:`~nassd.models.backend.SliceNet` (the
    context network, NNet): ``slice_net`` then folds the slices into an NHWC batch, and the
    convolutions take their channels-last kernels without a layout change per layer.
    """
    weights = [m.weight for m in model.modules() if isinstance(m, nn.Conv2d)]
    weights += [w for m in model.modules() if isinstance(m, SliceNet) for w in m.weights]
    for w in weights:
        w.data = w.data.contiguous(memory_format=torch.channels_last)
    return len(weights)


def depth_agreement(depth: torch.Tensor, reference: torch.Tensor) -> Dict[str, float]:
    """Median and 99th percentile of ``|depth - reference| / reference`` over finite pixels."""
    d, r = depth.double().flatten(), reference.double().flatten()
    keep = torch.isfinite(d) & torch.isfinite(r) & (r > 0)
    if not bool(keep.any()):
        raise ValueError("depth_agreement: the reference depth has no finite positive pixel")
    rel = ((d[keep] - r[keep]).abs() / r[keep]).float()
    return {"depth_rel_median": float(rel.median()),
            "depth_rel_p99": float(torch.quantile(rel, 0.99))}


def agrees(agreement: Dict[str, float], amp: str) -> bool:
    """Whether a :func:`depth_agreement` lies within :data:`DEPTH_TOLERANCE` for ``amp``."""
    median, p99 = DEPTH_TOLERANCE["bf16" if amp != "none" else "fp32"]
    return agreement["depth_rel_median"] <= median and agreement["depth_rel_p99"] <= p99


class _StageClock:
    """Per-stage elapsed times of one forward, from pre/post forward hooks."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.open: Dict[str, object] = {}
        self.spans: List[tuple] = []

    def now(self):
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def start(self, name: str) -> None:
        self.open[name] = self.now()

    def stop(self, name: str) -> None:
        self.spans.append((name, self.open.pop(name), self.now()))

    def totals(self) -> Dict[str, float]:
        """Milliseconds per stage, summed over the calls of one forward."""
        if self.cuda:
            torch.cuda.synchronize()
        out: Dict[str, float] = {}
        for name, a, b in self.spans:
            ms = a.elapsed_time(b) if self.cuda else 1e3 * (b - a)
            out[name] = out.get(name, 0.0) + ms
        self.spans.clear()
        return out


class FastInference(nn.Module):
    """A model prepared for fast evaluation; called like the model, without gradients.

    Args:
        model: a trained MVDNet or NASModel (put in eval mode; its weights are shared, and with
            ``channels_last`` its convolution weights are re-laid out in place).
        amp: ``"bf16"``, ``"fp16"`` or ``"none"`` (float32).
        channels_last: channels-last 3D convolution weights.
        channels_last_2d: channels-last 2D convolution weights (None: as ``channels_last``).
        compile: compile each stage with ``torch.compile``.
        backend, mode: passed to ``torch.compile`` (``"inductor"``; ``"eager"`` traces only).
        time_stages: record the time of every stage (see :meth:`stage_times`).
    """

    def __init__(self, model: nn.Module, amp: str = "bf16", channels_last: bool = True,
                 compile: bool = True, backend: str = "inductor", mode: Optional[str] = None,
                 time_stages: bool = False, channels_last_2d: Optional[bool] = None):
        super().__init__()
        if amp not in AMP_CHOICES:
            raise ValueError(f"amp must be one of {', '.join(AMP_CHOICES)}, got {amp!r}")
        self.model = model.eval()
        self.amp, self.channels_last, self.compiled = amp, bool(channels_last), bool(compile)
        self.stages = _stage_modules(model)
        self.channels_last_2d = self.channels_last if channels_last_2d is None else bool(channels_last_2d)
        if self.channels_last:
            to_channels_last_3d(model)
        if self.channels_last_2d:
            to_channels_last_2d(model)
        if self.compiled:
            for m in self.stages.values():
                m.forward = torch.compile(m.forward, backend=backend, mode=mode, dynamic=False)
        self.fallback_reason: Optional[str] = None
        self._clock: Optional[_StageClock] = None
        self._history: List[Dict[str, float]] = []
        self._hooks = []
        if time_stages:
            for name, m in self.stages.items():
                self._hooks.append(m.register_forward_pre_hook(self._stage_hook(name, "start")))
                self._hooks.append(m.register_forward_hook(self._stage_hook(name, "stop")))

    def _stage_hook(self, name: str, edge: str):
        def hook(*_):
            if self._clock is not None:
                getattr(self._clock, edge)(name)
        return hook

    def train(self, mode: bool = True) -> "FastInference":
        if mode:
            raise ValueError("FastInference is for evaluation only; train the model itself")
        return super().train(False)

    def _use_eager(self, reason: str) -> None:
        warnings.warn(f"fast inference: torch.compile failed ({reason}); running the eager "
                      "stages instead", RuntimeWarning, stacklevel=3)
        self.fallback_reason = reason
        for m in self.stages.values():
            m.__dict__.pop("forward", None)  # the class's eager forward again
        self.compiled = False

    def _run(self, args, kwargs) -> MVDNetOutput:
        device = args[0].device
        with torch.no_grad(), autocast(device, self.amp):
            return self.model(*args, **kwargs)

    def forward(self, *args, **kwargs) -> MVDNetOutput:
        """As the model's forward (ref_image, src_images, K, src_T_ref, return_probability)."""
        device = args[0].device
        self._clock = _StageClock(device) if self._hooks else None
        total = self._clock.now() if self._clock else None
        try:
            out = self._run(args, kwargs)
        except Exception as exc:  # noqa: BLE001 (any compile failure falls back to eager)
            if not self.compiled or isinstance(exc, torch.cuda.OutOfMemoryError):
                raise
            self._use_eager(f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}")
            if self._clock:
                self._clock = _StageClock(device)
                total = self._clock.now()
            out = self._run(args, kwargs)
        if self._clock:
            end = self._clock.now()
            self._clock.spans.append(("total", total, end))
            times = self._clock.totals()
            times["other"] = times["total"] - sum(v for k, v in times.items() if k != "total")
            self._history.append(times)
            self._clock = None
        return out

    def stage_times(self, skip: int = 1) -> Dict[str, float]:
        """Median milliseconds per forward of every stage (and ``total``, ``other``), over the
        timed forwards after the first ``skip`` (the first includes compilation)."""
        timed = self._history[skip:] if len(self._history) > skip else self._history[-1:]
        if not timed:
            return {}
        return {k: statistics.median(t.get(k, 0.0) for t in timed) for k in timed[0]}

    def reset_stage_times(self) -> None:
        self._history.clear()


def fast_inference(model: nn.Module, device: torch.device, amp: str = "bf16",
                   time_stages: bool = True) -> nn.Module:
    """The command line's ``--fast``. On a GPU: :class:`FastInference` with bf16, channels-last
    3D and 2D convolutions and ``torch.compile``. Elsewhere only the layout: channels-last
    weights in float32, not compiled (oneDNN's channels-last kernels: 1.3x at 320x240 on two
    cores, ``bench/results/infer-cpu.json``; inductor's CPU code is not what this path is for)."""
    if device.type != "cuda":
        return FastInference(model, amp="none", channels_last=True, compile=False,
                             time_stages=time_stages)
    return FastInference(model, amp=amp, time_stages=time_stages)


def format_stage_times(times: Dict[str, float]) -> str:
    """``features 3.1 ms, aggregation 9.0 ms, ...`` in pipeline order."""
    order = [s for s in (*STAGES, "other", "total") if s in times]
    return ", ".join(f"{name} {times[name]:.1f} ms" for name in order)
