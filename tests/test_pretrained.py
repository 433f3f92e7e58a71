"""The shipped model (models/): it loads, and on a real DeMoN sample it beats the untrained one.

Skipped only while no shipped model file exists (it comes from the GPU study, bench/RESULTS.md).
"""
import os
from pathlib import Path

import pytest

from cli_helpers import run_cli
from nassd.checkpoint import load_checkpoint, model_from_checkpoint
from nassd.data import DemonDataset
from nassd.datasets import ResizedDataset
from nassd.evaluate import evaluate_model
from nassd.train import build_model

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "nassd_synthetic_bf16.pt"
SAMPLES = Path(os.environ.get("NASSD_SAMPLE_DATA", REPO / ".." / "shared" / "data" / "demon_samples"))
pytestmark = pytest.mark.skipif(not SHIPPED.is_file(), reason=f"no shipped model at {SHIPPED}")


def sample_scenes() -> list[Path]:
    scenes = sorted(p for p in SAMPLES.iterdir() if (p / "cam.txt").is_file()) \
        if SAMPLES.is_dir() else []
    if not scenes:
        pytest.fail(f"no DeMoN samples at {SAMPLES} (set NASSD_SAMPLE_DATA)")
    return scenes


def test_shipped_model_is_better_than_untrained_on_a_demon_sample():
    ckpt = load_checkpoint(SHIPPED)
    assert ckpt.get("commit") and SHIPPED.stat().st_size <= 16 * 10 ** 6
    model, config = model_from_checkpoint(ckpt)
    dataset = ResizedDataset(DemonDataset(sample_scenes(), num_sources=None), (240, 320))
    depth_range = (config.model.mindepth, config.model.mindepth * config.model.num_planes)
    kwargs = dict(device="cpu", depth_range=depth_range, progress=False)
    trained = evaluate_model(model, dataset, **kwargs).summary["all"]["abs_rel"]
    untrained = evaluate_model(build_model(config), dataset, **kwargs).summary["all"]["abs_rel"]
    # a clear margin: bf16 rounding alone moves an untrained model's Abs Rel a little
    assert trained < 0.9 * untrained, (trained, untrained)


def test_infer_runs_the_shipped_model_on_cpu(tmp_path):
    assert run_cli("infer", "--checkpoint", SHIPPED, "--scene", sample_scenes()[0], "--size",
                   "240x320", "--device", "cpu", "--out-dir", tmp_path) == 0
    assert (tmp_path / "depth.npy").is_file() and (tmp_path / "points.ply").is_file()
