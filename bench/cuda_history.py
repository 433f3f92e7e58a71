"""What the CUDA caching allocator holds at a step's peak, and which line of code asked for it.

The probe's own count (``probe_memory.LiveTensors``) follows the tensors Python-level ops
allocate; ``torch.cuda.max_memory_allocated`` also sees what C++ allocates out of sight of the
dispatcher: cuDNN workspaces, an op kernel's temporaries, the allocator's 512-byte rounding.
Replaying the allocator's own history (``torch.cuda.memory._record_memory_history``) finds the
moment of the peak and every block alive then, with the Python frames that allocated it, so the
difference between the two counts gets a name.

    with AllocatorHistory(device) as history:
        step()
    peak_bytes, live = peak_of_trace(history.trace)
    rows = by_site(live)
"""
from __future__ import annotations

from collections import defaultdict
from typing import Dict, Iterable, List, Sequence, Tuple

import torch

# A frame from these parts of the repository names the site; torch's own Python frames do not
# (an allocation inside F.conv3d is charged to the line that called it).
_OWN = ("/nassd/", "/nassd_ext/", "/bench/", "/tests/")
_FREES = ("free_requested", "free_completed")


class AllocatorHistory:
    """Records the caching allocator's alloc/free events on ``device`` inside the block;
    ``trace`` is then that device's list of events, oldest first."""

    MAX_ENTRIES = 2_000_000

    def __init__(self, device: torch.device):
        self.device = torch.device(device)
        self.trace: List[dict] = []

    def __enter__(self) -> "AllocatorHistory":
        torch.cuda.synchronize(self.device)
        torch.cuda.memory._record_memory_history("all", context="alloc", stacks="python",
                                                 max_entries=self.MAX_ENTRIES,
                                                 clear_history=True)
        return self

    def __exit__(self, *exc) -> None:
        torch.cuda.synchronize(self.device)
        snapshot = torch.cuda.memory._snapshot()
        torch.cuda.memory._record_memory_history(None)
        index = self.device.index if self.device.index is not None else torch.cuda.current_device()
        self.trace = snapshot["device_traces"][index]
        if len(self.trace) >= self.MAX_ENTRIES:
            raise RuntimeError(f"the allocator history overflowed its {self.MAX_ENTRIES} "
                               "entries: the oldest events are lost and the peak would be wrong")


def peak_of_trace(trace: Sequence[dict]) -> Tuple[int, List[dict]]:
    """The highest allocated bytes over ``trace`` relative to its start, and the ``alloc``
    events of the blocks alive at that moment (largest first).

    A block counts from its ``alloc`` to its ``free_requested`` (the moment the allocator's
    allocated-bytes statistic drops; ``free_completed`` follows once the streams using it are
    done). Blocks allocated before the trace began and freed inside it lower the running total
    below zero, as they lower ``torch.cuda.memory_allocated``.
    """
    total, peak, peak_at = 0, 0, -1
    alive: Dict[int, dict] = {}
    for i, event in enumerate(trace):
        if event["action"] == "alloc":
            total += event["size"]
            alive[event["addr"]] = event
            if total > peak:
                peak, peak_at = total, i
        elif event["action"] in _FREES:
            # free_completed after its free_requested finds the block gone: counted once
            if event["action"] == "free_requested" or event["addr"] in alive:
                total -= event["size"]
            alive.pop(event["addr"], None)
    alive = {}
    for event in trace[:peak_at + 1]:
        if event["action"] == "alloc":
            alive[event["addr"]] = event
        elif event["action"] in _FREES:
            alive.pop(event["addr"], None)
    return peak, sorted(alive.values(), key=lambda e: -e["size"])


def site(frames: Iterable[dict]) -> str:
    """The innermost frame in the repository's own code, as ``file:line (function)``; the
    innermost frame at all where none is."""
    frames = list(frames)
    for frame in frames:
        if any(part in frame["filename"] for part in _OWN):
            return _format(frame)
    return _format(frames[0]) if frames else "(no Python frame)"


def _format(frame: dict) -> str:
    name = frame["filename"]
    for part in _OWN:
        if part in name:
            name = part.strip("/") + "/" + name.split(part, 1)[1]
            break
    return f"{name}:{frame['line']} ({frame['name']})"


def by_site(live: Sequence[dict], top: int = 15) -> List[Tuple[float, int, str]]:
    """(MiB, blocks, site) of the blocks alive at the peak, grouped by allocating site, largest
    first."""
    sizes, counts = defaultdict(int), defaultdict(int)
    for event in live:
        where = site(event.get("frames", ()))
        sizes[where] += event["size"]
        counts[where] += 1
    rows = sorted(sizes, key=lambda s: -sizes[s])[:top]
    return [(sizes[s] / 2 ** 20, counts[s], s) for s in rows]
