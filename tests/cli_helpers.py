"""Test helpers for the command-line and training tests: tiny data, a tiny model, a runner."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import yaml

from nassd.cli import main
from nassd.training.config import TrainConfig, apply_overrides
from nassd.data import write_synthetic_dataset

# The full architecture at widths a 2-core CPU trains in a fraction of a second per step.
TINY_MODEL = {"num_planes": 8, "mindepth": 0.5, "feature_channels": 8, "feature_base": 4,
              "feature_blocks": [1, 1, 1, 1], "volume_channels": 4, "context_widths": [4] * 6,
              "nnet_channels": 4, "nnet_widths": [4] * 6}
SIZE = (32, 48)


def write_tiny_data(root: Path) -> Path:
    """Three synthetic scenes of three 32x48 views: two train scenes, one test scene."""
    write_synthetic_dataset(root, num_scenes=3, views_per_scene=3, height=SIZE[0],
                            width=SIZE[1], seed=0, test_fraction=0.34)
    return root


def depth_in_millimetres(data_dir: Path, out: Path) -> Path:
    """A copy of a synthetic data set with its depth maps stored in millimetres."""
    shutil.copytree(data_dir, out)
    for scene in out.glob("scene_*"):
        for depth in scene.glob("[0-9][0-9][0-9][0-9].npy"):
            np.save(depth, np.load(depth) * 1000.0)
    return out


def train_tiny_model(root: Path, steps: int) -> tuple[Path, Path]:
    """Tiny data in ROOT/data and ``nassd train`` of the tiny model on it for STEPS steps, a
    checkpoint each step, the last kept, in ROOT/run: (data dir, the last step's checkpoint)."""
    data_dir = write_tiny_data(root / "data")
    config = write_tiny_config(root / "tiny.yaml", data_dir, root / "run")
    assert run_cli("train", "--config", config, "--steps", steps, "--ckpt-every", 1,
                   "--keep-last", 1, "--no-progress") == 0
    return data_dir, root / "run" / "checkpoints" / f"step_{steps:08d}.pt"


def write_tiny_config(path: Path, data_dir: Path, out_dir: Path, **top) -> Path:
    """A YAML config of the tiny model on ``data_dir`` (reference ops, on the CPU, where runs repeat exactly)."""
    config = {"model": TINY_MODEL,
              "data": {"dataset": "synthetic", "path": str(data_dir), "batch_size": 2,
                       "num_sources": 2},
              "out_dir": str(out_dir), "ops": "reference", "log_every": 1, "device": "cpu",
              **top}
    path.write_text(yaml.safe_dump(config))
    return path


def run_cli(*args) -> int:
    """``nassd ARGS`` in this process; returns the exit status."""
    return main([str(a) for a in args])


def tiny_config(data_dir, out_dir, **overrides) -> TrainConfig:
    """A training configuration of the tiny model on ``data_dir`` (CPU, reference ops)."""
    # CPU: exact repeatability needs deterministic kernels (cuDNN backward is not).
    values = {f"model.{k}": v for k, v in TINY_MODEL.items()}
    values.update({"data.path": str(data_dir), "data.batch_size": 2, "data.crop": [32, 32],
                   "ops": "reference", "out_dir": str(out_dir), "log_every": 1,
                   "ckpt_every": 2, "device": "cpu", **overrides})
    return apply_overrides(TrainConfig(), values)
