"""Whether a training step fits the GPU without activation checkpointing.

With ``checkpoint_activations`` unset, training on a GPU traces one step of the configured model
(forward, the NAS losses, backward) at the configured crop, batch and views on fake tensors on
the CPU (shapes and dtypes, no data: seconds at any resolution) and keeps checkpointing off when
that step's peak of live tensors fits the device's free memory with a margin. Recomputation
costs about a fifth of a step, and at the paper's 320x240 crops the step needs a tenth of a
card; at large resolutions memory is what limits training, and checkpointing is on.

    peak needed = 1.3 x traced peak + 16 bytes per parameter + 2 GiB
                  (allocator rounding and cuDNN workspaces; weight, gradient and two Adam moments)

The margin is from measured steps: on an H200 the allocator's peak was 6% above the trace for
the reference ops and 30% above it for the efficient formulation (its 3D convolutions' cuDNN
workspaces).
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import torch
from torch.multiprocessing.reductions import StorageWeakRef
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

GiB = 2.0 ** 30
MARGIN, PER_PARAMETER, RESERVE = 1.3, 16, 2 * GiB


def slice_net_working_set(volume, weights, shared, chunk: int, backward: bool) -> int:
    """Bytes of the tensors ``nassd::slice_net`` (or its backward) makes and frees inside itself,
    for one chunk of k slices folded into the batch (``csrc/ops/slice_net.cpp``).

    With channels c_0 = Cs + C (the chunk's input) and c_1..c_L (the layers' outputs), in units
    of one k-slice chunk of one channel (B k H W elements):
      forward, layer i:   c_i (its input) + 2 c_{i+1} (the convolution and the LeakyReLU)
      backward, layer i:  c_0 + ... + c_{i+1} (the recomputed inputs still needed)
                          + 2 c_{i+1} (the output gradient, through the LeakyReLU) + c_i (input's)
    The chunk's input is made by a copy (and a concatenation with ``shared``: 2 c_0).
    Convolution kernels' own buffers (im2col, cuDNN workspaces) are not counted.
    """
    B, C, S, H, W = volume.shape
    unit = B * min(int(chunk), S) * H * W * volume.element_size()
    c = [C + (int(shared.shape[1]) if shared is not None else 0)] + [int(w.shape[0]) for w in weights]
    most = c[0] * (2 if shared is not None else 1)
    for i in range(len(c) - 1):
        step = sum(c[:i + 2]) + 2 * c[i + 1] + c[i] if backward else c[i] + 2 * c[i + 1]
        most = max(most, step)
    return most * unit


def op_working_set(func, args, kwargs) -> int:
    """Bytes an op allocates and frees inside its kernel that a dispatch mode never sees: the
    fused ``slice_net``'s chunks (its other arguments as in its schema); 0 for other ops."""
    name = getattr(func, "_schema", None) and func._schema.name
    if name not in ("nassd::slice_net", "nassd::_slice_net_backward"):
        return 0
    backward = name == "nassd::_slice_net_backward"
    volume, weights, _, shared, _, _, chunk = args[1:8] if backward else args[:7]
    return slice_net_working_set(volume, weights, shared, chunk, backward)


class LiveStorages(TorchDispatchMode):
    """Bytes of the storages the ops make while active that are still alive, and their peak.

    A storage is alive while anything (a tensor, autograd's saved variables, a view) references
    it: a weak reference to the storage itself tells, whatever holds it. ``tag`` labels a new
    storage (None here); ``on_peak`` runs whenever the live bytes reach a new peak. The storages
    of ``existing`` (tensors made before, e.g. a step's inputs) are never counted, their views
    included. An op's own working set (:func:`op_working_set`) counts toward the peak on top of
    what is live after it, as ``transient`` (its bytes and op) while that peak is recorded.
    """

    def __init__(self, existing: Sequence[torch.Tensor] = ()):
        super().__init__()
        self.live: Dict[int, tuple] = {}   # storage id -> (weak reference, bytes, tag)
        self.bytes = self.peak = 0
        self.transient = (0, "")  # working set of the op at the peak being recorded
        self.existing = {t.untyped_storage()._cdata for t in existing}

    def tag(self, func, tensor: torch.Tensor):
        return None

    def on_peak(self) -> None:
        pass

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_leaves(out):
            if isinstance(t, torch.Tensor):
                storage = t.untyped_storage()
                key = storage._cdata
                if key in self.existing:
                    continue
                if key not in self.live or self.live[key][0].expired():
                    self.live[key] = (StorageWeakRef(storage), storage.nbytes(), self.tag(func, t))
                    self.bytes += storage.nbytes()
        # self.bytes counts storages that may have died since the last scan: an upper bound of
        # the live bytes, so only when it passes the peak can there be a new one (a scan per op
        # would make the trace quadratic in the number of live storages).
        working = op_working_set(func, args, kwargs or {})
        if self.bytes + working > self.peak:
            self.update(working, func.__name__ if working else "")
        return out

    def update(self, working: int = 0, op: str = "") -> None:
        """Drops the dead storages and counts the live bytes exactly; a new peak includes the
        ``working`` bytes of ``op`` that has just run."""
        for key in [k for k, (ref, *_) in self.live.items() if ref.expired()]:
            del self.live[key]
        self.bytes = sum(n for _, n, _ in self.live.values())
        if self.bytes + working > self.peak:
            self.peak = self.bytes + working
            self.transient = (working, op)
            self.on_peak()
            self.transient = (0, "")


@contextlib.contextmanager
def no_value_checks():
    """Fake tensors have no values to check (finite pose, invertible K): the checks of
    ``nassd_ext`` are skipped, as under torch.compile."""
    flag = torch.compiler._is_compiling_flag
    torch.compiler._is_compiling_flag = True
    try:
        yield
    finally:
        torch.compiler._is_compiling_flag = flag


def traced_step_peak(config, checkpoint: bool, efficient: bool,
                     size: Optional[tuple] = None) -> int:
    """Peak bytes of live tensors in one training step of ``config`` (model, batch, source
    views, amp) on images of ``size`` (h, w; default the crop), traced on fake tensors;
    parameters and inputs are not counted."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from nassd.training.losses import NASLoss
    from nassd.models import NASModel
    from nassd.runtime.precision import autocast

    height, width = size if size is not None else config.data.crop
    B, V = config.data.batch_size, config.data.num_sources
    with FakeTensorMode(allow_non_fake_inputs=True), no_value_checks():
        model = NASModel.build(**config.model.build_kwargs(), ops=config.ops,
                               checkpoint=checkpoint, efficient=efficient).train()
        trainable = {id(p) for p in model.trainable_parameters()}
        for p in model.parameters():
            p.requires_grad_(id(p) in trainable)
        loss_fn = NASLoss(config.model.mindepth, config.model.num_planes, config.loss.lambda_z,
                          config.loss.lambda_n, config.loss.lambda_c, ops=config.ops)
        ref, src = torch.rand(B, 3, height, width), torch.rand(B, V, 3, height, width)
        K, T = torch.rand(B, 3, 3), torch.rand(B, V, 4, 4)
        depth, normal = torch.rand(B, 1, height, width), torch.rand(B, 3, height, width)
        live = LiveStorages()
        with live:
            with autocast(torch.device("cpu"), config.amp):
                output = model(ref, src, K, T)
            terms = loss_fn(output, depth, normal if config.model.with_nnet else None, K)
            terms["total"].backward()
    return live.peak


@dataclass
class Plan:
    checkpoint: bool
    reason: str


def plan_checkpointing(config, device: torch.device, efficient: bool,
                       free_bytes: Optional[int] = None, size: Optional[tuple] = None) -> Plan:
    """Checkpointing on unless the traced step without it, on images of ``size`` (default the
    crop), fits ``device``'s free memory (``free_bytes``, default ``torch.cuda.mem_get_info``)
    with the module's margin."""
    try:
        peak = traced_step_peak(config, checkpoint=False, efficient=efficient, size=size)
    except Exception as error:  # noqa: BLE001 - any failure to trace keeps the safe choice
        return Plan(True, f"on: the step could not be traced without it ({error})")
    if free_bytes is None:
        free_bytes = torch.cuda.mem_get_info(device)[0]
    from nassd.models import NASModel

    with torch.device("meta"):
        parameters = sum(p.numel() for p in NASModel.build(**config.model.build_kwargs())
                         .parameters())
    needed = MARGIN * peak + PER_PARAMETER * parameters + RESERVE
    fits = needed <= free_bytes
    return Plan(not fits, f"{'off' if fits else 'on'}: a step without it needs about "
                          f"{needed / GiB:.1f} GiB, {free_bytes / GiB:.1f} GiB are free")
