"""The CPU allocator's peak over a real step, and the ops running at it.

The probe's own count (``probe_memory.LiveTensors``, fake tensors on the CPU) follows the
tensors Python-level ops allocate. What a C++ kernel allocates inside itself (an op's
temporaries, the column buffer of a convolution that takes ATen's im2col path instead of
oneDNN's) is out of its sight. ``torch.profiler`` with ``profile_memory=True`` records every
allocation and free of the CPU allocator made while it is on (a block allocated before is never
counted, nor its free), so replaying those records in time order gives the peak, and the op
events spanning that moment say what was running:

    with CpuAllocations() as allocations:
        step()
    allocations.peak_bytes, allocations.ops_at_peak
"""
from __future__ import annotations

from typing import Iterable, List, Optional, Sequence, Tuple

from torch.profiler import ProfilerActivity, profile


def allocation_peak(records: Iterable[Tuple[int, int]]) -> Tuple[int, Optional[int]]:
    """(peak bytes, time of the peak) of (time_ns, bytes) records: an allocation's bytes
    positive, a free's negative; (0, None) if nothing was allocated."""
    live, peak, when = 0, 0, None
    for t, n in sorted(records):
        live += n
        if live > peak:
            peak, when = live, t
    return peak, when


def spanning(spans: Sequence[Tuple[str, int, int]], t: Optional[int]) -> List[str]:
    """Names of the (name, start_ns, end_ns) spans that contain t, innermost (shortest) first."""
    if t is None:
        return []
    inside = [(end - start, name) for name, start, end in spans if start <= t <= end]
    return [name for _, name in sorted(inside)]


class CpuAllocations:
    """Records the CPU allocator inside the block; then ``peak_bytes`` (above what was
    allocated when it began) and ``ops_at_peak`` (innermost first)."""

    def __init__(self):
        self.peak_bytes, self.ops_at_peak = 0, []
        self._profile = profile(activities=[ProfilerActivity.CPU], profile_memory=True)

    def __enter__(self) -> "CpuAllocations":
        self._profile.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._profile.__exit__(*exc)
        events = self._profile.profiler.kineto_results.events()
        records = [(e.start_ns(), e.nbytes()) for e in events if e.name() == "[memory]"]
        self.peak_bytes, when = allocation_peak(records)
        self.ops_at_peak = spanning([(e.name(), e.start_ns(), e.end_ns()) for e in events
                                     if e.name() != "[memory]"], when)
