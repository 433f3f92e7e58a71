"""Fast inference (nassd.models.inference) and its benchmark, on the CPU at a tiny size."""
import json
import os
import sys

import pytest
import torch

from model_helpers import randomise_batch_norms
from nassd.models import MVDNet
from nassd.models.inference import (DEPTH_TOLERANCE, FastInference, agrees, depth_agreement,
                                    fast_inference)

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
import bench_infer  # noqa: E402
from bench_train import TINY, make_batch  # noqa: E402


def tiny_model(seed=0):
    torch.manual_seed(seed)
    return MVDNet(num_planes=8, mindepth=0.5, **TINY).eval()


@pytest.fixture(scope="module")
def batch():
    return make_batch(32, 24, 1, 2, "cpu", planes=8)[:4]


@pytest.fixture(scope="module")
def eager_depth(batch):
    with torch.no_grad():
        return tiny_model()(*batch).depth


def test_bf16_channels_last_agrees_with_eager_fp32(batch, eager_depth):
    runner = FastInference(tiny_model(), amp="bf16", channels_last=True, compile=False,
                           time_stages=True)
    convs = [m for m in runner.modules() if isinstance(m, torch.nn.Conv3d)]
    assert convs and all(m.weight.is_contiguous(memory_format=torch.channels_last_3d)
                         for m in convs)
    context = runner.model.context.net.weights
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in context)
    out = runner(*batch)
    assert out.depth.dtype == torch.float32
    agreement = depth_agreement(out.depth, eager_depth)
    assert agrees(agreement, "bf16"), agreement
    times = runner.stage_times(skip=0)
    assert set(times) == {"features", "aggregation", "context", "nnet", "other", "total"}
    assert times["total"] >= times["features"] + times["aggregation"] > 0


def test_compile_failure_falls_back_to_eager(batch, eager_depth):
    def broken_backend(gm, example_inputs):
        raise RuntimeError("no compiler here")

    runner = FastInference(tiny_model(), amp="none", channels_last=False, backend=broken_backend)
    with pytest.warns(RuntimeWarning, match="torch.compile failed"):
        out = runner(*batch)
    assert "no compiler here" in runner.fallback_reason and not runner.compiled
    torch.testing.assert_close(out.depth, eager_depth)
    torch.testing.assert_close(runner(*batch).depth, eager_depth)  # eager for good


@pytest.mark.parametrize("amp,dtype", [("bf16", torch.bfloat16), ("none", torch.float32)])
def test_amp_sets_the_convolutions_dtype(batch, amp, dtype):
    runner = FastInference(tiny_model(), amp=amp, channels_last=False, compile=False)
    seen = []
    for m in runner.model.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d)):
            m.register_forward_hook(lambda module, args, out: seen.append(out.dtype))
    runner(*batch)
    assert seen and set(seen) == {dtype}


def test_a_model_in_train_mode_is_evaluated_in_eval_mode(batch):
    # BatchNorm with running statistics unlike any batch's: train and eval mode differ.
    eager = randomise_batch_norms(tiny_model(seed=3)).eval()
    with torch.no_grad():
        expected = eager(*batch)
    model = randomise_batch_norms(tiny_model(seed=3)).train()
    runner = FastInference(model, amp="none", channels_last=False, compile=False)
    out = runner(*batch)
    torch.testing.assert_close(out.depth, expected.depth)
    torch.testing.assert_close(out.normal, expected.normal)


def test_depth_agreement_and_tolerance():
    ref = torch.full((1, 1, 10, 10), 2.0)
    off = ref.clone()
    off[0, 0, 0, :5] = 2.2  # 5% of the pixels 10% off
    a = depth_agreement(off, ref)
    assert a["depth_rel_median"] == 0.0 and a["depth_rel_p99"] == pytest.approx(0.1, rel=1e-5)
    assert agrees(a, "bf16") and not agrees(a, "none")
    assert DEPTH_TOLERANCE["fp32"][1] < 0.1 <= DEPTH_TOLERANCE["bf16"][1]
    with pytest.raises(ValueError, match="amp must be"):
        FastInference(tiny_model(), amp="fp8")


def test_fast_flag_on_cpu_lays_out_the_weights_only(batch, eager_depth):
    runner = fast_inference(tiny_model(), torch.device("cpu"))
    assert isinstance(runner, FastInference) and not runner.compiled and runner.amp == "none"
    two_d = [m.weight for m in runner.modules() if isinstance(m, torch.nn.Conv2d)]
    two_d += list(runner.model.context.net.weights)
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in two_d)
    out = runner(*batch)
    agreement = depth_agreement(out.depth, eager_depth)
    assert agrees(agreement, "none"), agreement


def test_bench_infer_tiny(tmp_path):
    # The fast path compiled (traced by dynamo, run eagerly) against the eager fp32 baseline,
    # which the script always runs first and reports only when asked for.
    path = tmp_path / "infer.json"
    rows = bench_infer.main(["--device", "cpu", "--tiny", "--sizes", "32x24:1", "--planes", "8",
                             "--iters", "1", "--warmup", "1", "--compile-backend", "eager",
                             "--settings", "fast:fp32", "--json", str(path)])
    saved = json.loads(path.read_text())
    assert saved["rows"] == rows and saved["facts"]["card"] and saved["facts"]["command"]
    (row,) = rows
    assert (row["setting"], row["dtype"], row["status"]) == ("fast", "fp32", "ok")
    for key in ("size", "batch", "step_ms", "peak_mb", "card", "torch", "commit", "command"):
        assert key in row
    assert row["step_ms"] > 0 and row["stages_ms"]["total"] > 0
    assert row["agrees"] and row["depth_rel_p99"] <= DEPTH_TOLERANCE["fp32"][1]
