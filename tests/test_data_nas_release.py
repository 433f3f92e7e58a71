"""The NAS release's layout, written here file by file as the release ships it:

    dataset/train/train.txt, dataset/train/<scene>/NNNN.jpg, NNNN.npy, cam.txt, poses.txt
    dataset/new_normals/<scene>/NNNN_normal.npy      (H, W, 3) float16 (n + 1) / 2

The normals live beside ``train/``, not inside it; a sample whose normal file is missing is
counted and reported, and ``require_normals`` makes it an error.
"""
import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from cli_helpers import run_cli, write_tiny_config
from nassd.data.demon import DemonDataset
from nassd.data.datasets import build_dataset

H, W, FRAMES = 12, 16, 3
K = np.array([[14.0, 0.0, 7.5], [0.0, 14.0, 5.5], [0.0, 0.0, 1.0]])


def write_release(root, scenes=("scene_a", "scene_b"), normals=True):
    """A tiny NAS-release tree; the normal of every frame faces the camera along -z, tilted by a
    per-frame angle about x, so each file is recognisable."""
    rng = np.random.default_rng(0)
    train = root / "train"
    train.mkdir(parents=True)
    (train / "train.txt").write_text("".join(f"{s}\n" for s in scenes))
    for scene in scenes:
        folder = train / scene
        folder.mkdir()
        np.savetxt(folder / "cam.txt", K)
        poses = []
        for f in range(FRAMES):
            Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(folder / f"{f:04d}.jpg")
            np.save(folder / f"{f:04d}.npy", np.full((H, W), 2.0 + f, np.float32))
            poses.append(np.hstack([np.eye(3), [[0.1 * f], [0.0], [0.0]]]).reshape(-1))
        np.savetxt(folder / "poses.txt", np.array(poses))
        if normals:
            (root / "new_normals" / scene).mkdir(parents=True)
            for f in range(FRAMES):
                n = np.array([0.0, np.sin(0.1 * (f + 1)), -np.cos(0.1 * (f + 1))])
                encoded = np.broadcast_to((n + 1) / 2, (H, W, 3)).astype(np.float16)
                np.save(root / "new_normals" / scene / f"{f:04d}_normal.npy", encoded)
    return train


def frame_normal(f):
    return torch.tensor([0.0, np.sin(0.1 * (f + 1)), -np.cos(0.1 * (f + 1))], dtype=torch.float32)


def test_normals_beside_the_split_folder_are_read(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dataset = DemonDataset(write_release(tmp_path), "train", require_normals=True)
    assert len(dataset) == 2 * FRAMES and dataset.samples_with_normals == 2 * FRAMES
    for index in range(FRAMES):
        normal = dataset[index]["normal"]
        expected = frame_normal(index)[:, None, None].expand(3, H, W)
        torch.testing.assert_close(normal, expected, atol=2e-3, rtol=0)


def test_missing_normal_files_are_counted_and_required_on_demand(tmp_path):
    train = write_release(tmp_path)
    (tmp_path / "new_normals" / "scene_a" / "0001_normal.npy").unlink()
    for path in (tmp_path / "new_normals" / "scene_b").iterdir():
        path.unlink()
    with pytest.warns(UserWarning, match=r"4 of 6 samples have no normal file"):
        dataset = DemonDataset(train, "train")
    assert dataset.samples_with_normals == 2
    # every sample still has the key (so batches collate); a missing file gives "no normal"
    assert (dataset[1]["normal"] == 0).all() and (dataset[0]["normal"] != 0).any()
    torch.utils.data.default_collate([dataset[0], dataset[1]])
    with pytest.raises(FileNotFoundError, match=r"4 of 6 samples .*new_normals/scene_a/0001"):
        DemonDataset(train, "train", require_normals=True)


def test_a_data_set_without_normals_is_quiet_unless_they_are_required(tmp_path):
    train = write_release(tmp_path, normals=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dataset = DemonDataset(train, "train")
    assert dataset.samples_with_normals == 0 and "normal" not in dataset[0]
    with pytest.raises(FileNotFoundError, match="6 of 6 samples have no normal file"):
        build_dataset("demon", train, "train", None, require_normals=True)


def test_require_normals_on_a_reader_without_normals_is_an_error(tmp_path):
    (tmp_path / "image_2").mkdir()
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(tmp_path / "image_2" / "000000_10.png")
    with pytest.raises(ValueError, match="kitti.*no normal"):
        build_dataset("kitti", tmp_path, require_normals=True)


class _Built(Exception):
    """Raised in place of building the model: the data set part of ``nassd train`` is done."""


def test_train_says_how_many_samples_carry_normals(tmp_path, capsys, monkeypatch):
    train = write_release(tmp_path / "dataset", scenes=("scene_a",))
    (tmp_path / "dataset" / "new_normals" / "scene_a" / "0002_normal.npy").unlink()
    config = write_tiny_config(tmp_path / "config.yaml", train, tmp_path / "run")

    def stop(config, device="cpu", checkpoint=None):
        raise _Built

    monkeypatch.setattr("nassd.training.loop.build_model", stop)     # no training step needed
    with pytest.warns(UserWarning, match="1 of 3 samples"), pytest.raises(_Built):
        run_cli("train", "--config", config, "--dataset", "demon", "--steps", "1")
    assert "2 of 3 training samples carry normals" in capsys.readouterr().out
    assert run_cli("train", "--config", config, "--dataset", "demon", "--steps", "1",
                   "--require-normals") == 1
    assert "1 of 3 samples have no normal file" in capsys.readouterr().err
