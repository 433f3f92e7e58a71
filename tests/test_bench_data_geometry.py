"""bench/data_geometry.py measures a data set's baselines, rotations, depths and intrinsics."""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "bench"))
import data_geometry  # noqa: E402
from nassd.data.synthetic.dataset import write_synthetic_dataset  # noqa: E402


def test_geometry_of_a_written_data_set(tmp_path):
    write_synthetic_dataset(tmp_path, 2, 2, 24, 32, seed=1, textures="photo")
    summary = data_geometry.summarise(tmp_path)
    assert summary["scenes"] == 2 and set(summary["quantiles"]) == set(data_geometry.COLUMNS)
    row = summary["rows"]["scene_00000"]
    scene = tmp_path / "scene_00000"
    K = np.loadtxt(scene / "cam.txt")
    P = np.loadtxt(scene / "poses.txt").reshape(2, 3, 4)
    centers = [-p[:, :3].T @ p[:, 3] for p in P]
    assert row["baseline_m"] == pytest.approx(np.linalg.norm(centers[1] - centers[0]), abs=1e-4)
    assert row["depth_median"] == pytest.approx(np.median(np.load(scene / "0000.npy")), abs=1e-4)
    assert row["focal_over_width"] == pytest.approx(K[0, 0] / 32, abs=1e-4)
    assert 0 < row["rotation_deg"] < 30


def test_a_folder_without_scenes_is_named(tmp_path):
    with pytest.raises(SystemExit, match="no scene folders"):
        data_geometry.summarise(tmp_path)
