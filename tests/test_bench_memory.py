"""The memory probe and the loss-curve check (bench/), at tiny sizes on the CPU."""
import json
import os
import sys
import time

import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "bench"))
import cpu_allocations  # noqa: E402
import cuda_history  # noqa: E402
import loss_curve  # noqa: E402
import probe_memory  # noqa: E402

from model_helpers import single_thread  # noqa: E402

_single_thread = pytest.fixture(scope="module", autouse=True)(single_thread)


@pytest.fixture(scope="module")
def three_settings():
    """The probe of the three settings at a tiny size, run once for the tests that read it."""
    return {r["setting"]: r for r in probe_memory.main(
        ["--sizes", "64x48:1", "--planes", "8", "--tiny", "--combos", "authors:fp32",
         "torch_best:fp32", "efficient:fp32"])}


def test_probe_counts_what_each_setting_keeps(three_settings):
    rows = three_settings
    saved = {k: sum(r["saved_mb"].values()) for k, r in rows.items()}
    held = {k: sum(r["held_mb"].values()) for k, r in rows.items()}
    # Checkpointing keeps less than the authors' formulation; the efficient one less again.
    assert saved["authors"] > saved["torch_best"] > saved["efficient"] > 0
    assert held["torch_best"] > held["efficient"]
    for r in rows.values():
        assert r["fake"] and set(r["saved_mb"]) <= {"features", "aggregation", "context", "nnet",
                                                    "mvdnet"}
        assert r["peak_mb"] >= sum(r["held_mb"].values()) > 0
        assert sum(r["at_peak_backward_mb"].values()) == pytest.approx(r["peak_backward_mb"])


def test_loss_curve_check_flags_diverging_curves():
    same = loss_curve.check({"reference": [2.0, 1.5, 1.0], "efficient": [2.0, 1.5001, 1.0]},
                            first=2, first_rtol=1e-3, final_rtol=0.05)
    assert same["ok"] and same["first_max_rel"] == pytest.approx(1e-4 / 1.5)
    apart = loss_curve.check({"reference": [2.0, 1.5, 1.0], "efficient": [2.0, 1.6, 1.0]},
                             first=2, first_rtol=1e-3, final_rtol=0.05)
    assert not apart["first_ok"] and not apart["ok"]
    with pytest.raises(ValueError, match="20 needed"):
        loss_curve.check({"reference": [1.0], "efficient": [1.0]}, 20, 1e-3, 0.05)


def test_loss_curve_runs_nassd_train_both_ways(tmp_path):
    record = loss_curve.main(["--out", str(tmp_path), "--device", "cpu", "--tiny", "--steps", "2",
                              "--first", "2", "--size", "32x48", "--scenes", "3", "--planes", "8"])
    losses = record["losses"]
    assert len(losses["reference"]) == len(losses["efficient"]) == 2
    assert record["check"]["ok"], record["check"]
    assert "--no-efficient" in record["commands"]["reference"]
    saved = json.loads((tmp_path / "loss_curve.json").read_text())
    assert saved["losses"] == losses
    assert (tmp_path / "loss_curve.png").stat().st_size > 0


def test_probe_counts_the_arithmetic_of_each_setting(three_settings):
    rows = three_settings
    context = {k: (r["tflop"]["forward"]["context"], r["tflop"]["backward"]["context"])
               for k, r in rows.items()}
    forward = context["authors"][0]
    assert forward > 0
    # The fused slice_net's formula counts what the reference ops' convolutions count.
    assert context["efficient"][0] == pytest.approx(forward)
    # Backward: input and weight gradients (2x); under checkpointing the forward again (3x).
    assert context["authors"][1] == pytest.approx(2 * forward)
    assert context["torch_best"][1] == pytest.approx(3 * forward)
    assert context["efficient"][1] == pytest.approx(3 * forward)
    total = {k: sum(sum(p.values()) for p in r["tflop"].values()) for k, r in rows.items()}
    assert total["torch_best"] > total["authors"]


def test_probe_times_each_part_of_real_steps():
    start = time.perf_counter()
    (row,) = probe_memory.main(["--sizes", "64x48:1", "--planes", "8", "--tiny", "--combos",
                                "efficient:fp32", "--time-steps", "2"])
    wall_ms = 1e3 * (time.perf_counter() - start)
    forward, backward = row["ms"]["forward"], row["ms"]["backward"]
    for part in ("features", "aggregation", "context", "nnet"):
        assert forward[part] > 0 and backward[part] > 0, (part, row["ms"])
    # The intervals between marks add up to the timed step, a part of the call.
    assert 0 < sum(forward.values()) + sum(backward.values()) < wall_ms


def test_allocator_history_names_what_is_alive_at_its_peak():
    def frame(path, line):
        return {"filename": path, "line": line, "name": "f"}

    chunked = [frame("/usr/lib/torch/nn/functional.py", 5),
               frame("/repo/python/nassd/models/lean/chunked.py", 10)]
    probe = [frame("/repo/bench/probe_memory.py", 3)]

    def event(action, addr, size, frames=()):
        return {"action": action, "addr": addr, "size": size, "frames": list(frames)}

    trace = [event("free_requested", 1, 100),           # allocated before the trace began
             event("free_completed", 9, 7),             # requested before it: counted there
             event("alloc", 2, 1000, chunked),
             event("alloc", 3, 500, probe),
             event("free_requested", 3, 500),
             event("free_completed", 3, 500),           # the same free: once
             event("segment_alloc", 4, 1 << 20),        # the cache growing is not allocation
             event("alloc", 4, 2000, chunked),          # -100 + 1000 + 2000: the peak
             event("free_requested", 2, 1000),
             event("free_requested", 4, 2000),
             event("alloc", 5, 2500, probe)]            # 2400: below it
    peak, alive = cuda_history.peak_of_trace(trace)
    assert peak == 2900
    assert [e["addr"] for e in alive] == [4, 2]
    assert cuda_history.by_site(alive) == [
        (3000 / 2 ** 20, 2, "nassd/models/lean/chunked.py:10 (f)")]
    assert cuda_history.site(trace[3]["frames"]) == "bench/probe_memory.py:3 (f)"
    assert cuda_history.site([frame("/usr/lib/torch/x.py", 1)]) == "/usr/lib/torch/x.py:1 (f)"
    assert cuda_history.peak_of_trace(trace[:2]) == (0, [])


def test_allocator_history_is_refused_off_cuda():
    with pytest.raises(SystemExit):
        probe_memory.main(["--sizes", "64x48:1", "--tiny", "--cuda-history", "5"])


def test_cpu_allocations_replay_finds_the_peak_and_the_ops_at_it():
    # (time, bytes), out of time order: live 100, 400, 50, 550, 0 -> the peak is at t=4
    records = [(3, -350), (1, 100), (5, -550), (4, 500), (2, 300)]
    assert cpu_allocations.allocation_peak(records) == (550, 4)
    assert cpu_allocations.allocation_peak([]) == (0, None)
    spans = [("outer", 0, 10), ("inner", 3, 5), ("after", 6, 9)]
    assert cpu_allocations.spanning(spans, 4) == ["inner", "outer"]
    assert cpu_allocations.spanning(spans, None) == []


def test_cpu_allocations_see_what_a_kernel_allocates_inside():
    x = torch.randn(1, 1, 6, 40, 40)
    w = torch.randn(32, 1, 3, 3, 3)
    with cpu_allocations.CpuAllocations() as allocations:
        # One input channel, batch 1: ATen's own 3D convolution, whose column buffer (27 taps
        # per output pixel) the dispatcher never sees, is larger than the output alone.
        y = torch.nn.functional.conv3d(x, w, padding=1)
    output = y.numel() * y.element_size()
    assert allocations.peak_bytes >= output + 27 * x.numel() * x.element_size()
    assert "aten::conv3d" in allocations.ops_at_peak


def test_probe_gives_the_cpu_allocators_peak_of_a_real_step():
    (row,) = probe_memory.main(["--sizes", "64x48:1", "--planes", "8", "--tiny", "--combos",
                                "torch_best:fp32", "--cpu-allocations"])
    real = row["cpu_allocations"]
    assert real["peak_mb"] > 0 and real["ops_at_peak"]
    with pytest.raises(SystemExit):
        probe_memory.main(["--device", "cuda", "--sizes", "64x48:1", "--cpu-allocations"])
