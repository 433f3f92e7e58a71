"""The shipped model (models/): it loads, and it beats the untrained model of its configuration
on photographic synthetic scenes rendered here and on the real DeMoN samples.

Skipped while no shipped model file exists; the DeMoN cases also while no samples are found.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import run_cli
from sample_data import DEMON_SAMPLES, demon_scenes
from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint
from nassd.data import DemonDataset
from nassd.data.synthetic.dataset import write_synthetic_dataset
from nassd.data.datasets import ResizedDataset
from nassd.evaluation.evaluator import evaluate_model
from nassd.training.shipped import shipped_model
from nassd.training.loop import build_model

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "nassd_synthetic_bf16.pt"
pytestmark = pytest.mark.skipif(not SHIPPED.is_file(), reason=f"no shipped model at {SHIPPED}")


def sample_scenes() -> list[Path]:
    return demon_scenes()


def abs_rel_trained_and_untrained(dataset) -> tuple[float, float]:
    ckpt = load_checkpoint(SHIPPED)
    assert ckpt.get("commit") and ckpt.get("weights_dtype") in ("bf16", "fp16")
    assert SHIPPED.stat().st_size <= 16 * 10 ** 6
    model, config = model_from_checkpoint(ckpt)
    depth_range = (config.model.mindepth, config.model.mindepth * config.model.num_planes)
    kwargs = dict(device="cpu", depth_range=depth_range, progress=False, batch_size=4)
    trained = evaluate_model(model, dataset, **kwargs).summary["all"]["abs_rel"]
    untrained = evaluate_model(build_model(config), dataset, **kwargs).summary["all"]["abs_rel"]
    return trained, untrained


def test_shipped_model_is_better_than_untrained_on_a_demon_sample():
    dataset = ResizedDataset(DemonDataset(sample_scenes(), num_sources=None), (240, 320))
    trained, untrained = abs_rel_trained_and_untrained(dataset)
    # a clear margin: bf16 rounding alone moves an untrained model's Abs Rel a little
    assert trained < 0.9 * untrained, (trained, untrained)


def test_shipped_model_is_better_than_untrained_on_new_photographic_scenes(tmp_path):
    # Scenes of a seed the model was not trained on (its data: seed 0), rendered here.
    scenes = write_synthetic_dataset(tmp_path, 2, 3, 240, 320, seed=12345, test_fraction=0.0,
                                     textures="photo")
    dataset = DemonDataset(scenes, num_sources=None)
    trained, untrained = abs_rel_trained_and_untrained(dataset)
    assert trained < 0.8 * untrained, (trained, untrained)


def test_shipped_model_names_no_path_of_a_machine():
    # The file travels with the package: its config may name folders of the recipe (relative to
    # the repository), never an absolute path of the machine that trained it.
    def strings(value):
        if isinstance(value, dict):
            return [s for v in value.values() for s in strings(v)]
        if isinstance(value, (list, tuple)):
            return [s for v in value for s in strings(v)]
        return [value] if isinstance(value, str) else []

    ckpt = load_checkpoint(SHIPPED)
    found = strings({key: value for key, value in ckpt.items() if key != "model"})
    assert found and not [s for s in found if Path(s).is_absolute() or s.startswith("~")], found


def test_infer_runs_the_shipped_model_on_cpu(tmp_path):
    assert run_cli("infer", "--checkpoint", SHIPPED, "--scene", sample_scenes()[0], "--size",
                   "240x320", "--device", "cpu", "--out-dir", tmp_path) == 0
    assert (tmp_path / "depth.npy").is_file() and (tmp_path / "points.ply").is_file()


def test_infer_defaults_to_the_shipped_model(tmp_path, capsys):
    # Without --checkpoint, infer says it runs the shipped model and gives what naming it gives.
    assert shipped_model().read_bytes() == SHIPPED.read_bytes()
    scene = write_synthetic_dataset(tmp_path / "data", 1, 3, 60, 80, seed=7, test_fraction=0.0,
                                    textures="photo")[0]
    assert run_cli("infer", "--scene", scene, "--device", "cpu", "--out-dir", tmp_path / "a") == 0
    assert f"using the shipped model {shipped_model()}" in capsys.readouterr().out
    assert run_cli("infer", "--checkpoint", SHIPPED, "--scene", scene, "--device", "cpu",
                   "--out-dir", tmp_path / "b") == 0
    np.testing.assert_array_equal(np.load(tmp_path / "a" / "depth.npy"),
                                  np.load(tmp_path / "b" / "depth.npy"))


def test_without_a_checkpoint_infer_and_viz_run_the_shipped_model_at_its_size(tmp_path):
    # The DeMoN samples are 480x640; the shipped model was trained at 240x320.
    assert run_cli("infer", "--scene", sample_scenes()[0], "--device", "cpu",
                   "--out-dir", tmp_path / "infer") == 0
    assert np.load(tmp_path / "infer" / "depth.npy").shape == (240, 320)
    assert run_cli("viz", "--device", "cpu", "--pixel", "160,120",
                   "--out-dir", tmp_path / "viz") == 0
    assert (tmp_path / "viz" / "overview.png").stat().st_size > 0


def test_reconstruct_runs_the_shipped_model_at_its_size_unless_told(tmp_path, monkeypatch):
    import nassd.commands.reconstruct as command

    sizes = []
    monkeypatch.setattr(command, "reconstruct",
                        lambda *args, max_size, **kwargs: sizes.append(max_size))
    assert run_cli("reconstruct", tmp_path, tmp_path / "out", "--device", "cpu") == 0
    assert run_cli("reconstruct", tmp_path, tmp_path / "out", "--device", "cpu",
                   "--max-size", 480) == 0
    assert run_cli("reconstruct", tmp_path, tmp_path / "out", "--device", "cpu",
                   "--checkpoint", SHIPPED) == 0
    assert sizes == [320, 480, 640]


def test_evaluate_without_a_checkpoint_scores_the_shipped_model_on_the_samples(tmp_path):
    # The shipped model's training data is not on a user's machine: the repository's samples
    # at the model's size are scored instead, with the numbers of --data demon=... --size 240x320.
    assert run_cli("evaluate", "--device", "cpu", "--out-dir", tmp_path / "default",
                   "--no-progress") == 0
    assert run_cli("evaluate", "--device", "cpu", "--out-dir", tmp_path / "named",
                   "--data", f"demon={DEMON_SAMPLES}", "--size", "240x320", "--no-progress") == 0
    default, named = (json.loads((tmp_path / d / "metrics.json").read_text())["results"]
                      for d in ("default", "named"))
    assert list(default) == ["demon"] and default == named
