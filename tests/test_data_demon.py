import shutil
import warnings

import numpy as np
import pytest
import torch

from data_helpers import angle_degrees, mean_abs_error, warp_to_reference
from sample_data import MVS_SCENE, SUN3D_SCENE
from nassd.data.demon import DemonDataset
from nassd.data.geometry import backproject
from nassd.data.normal_files import nas_normal_path, read_nas_normal, write_nas_normal
from nassd.data.synthetic.dataset import write_synthetic_dataset

SCENES = [MVS_SCENE, SUN3D_SCENE]


@pytest.fixture(scope="module")
def real():
    return DemonDataset(SCENES)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_synthetic_dataset(root, num_scenes=2, views_per_scene=4, height=96, width=128, seed=3)
    return root


def test_real_samples_shapes_and_intrinsics(real):
    assert len(real) == 4                      # two scenes of two frames, each frame a reference
    sample = real[0]
    assert sample["ref_image"].shape == (3, 480, 640)
    assert sample["src_images"].shape == (1, 3, 480, 640)
    assert sample["depth"].shape == (1, 480, 640)
    assert sample["src_T_ref"].shape == (1, 4, 4)
    assert "normal" not in sample and "labels" not in sample
    assert 0 <= sample["ref_image"].min() and sample["ref_image"].max() <= 1
    expected_K = torch.tensor([[570.3422, 0, 320], [0, 570.3422, 240], [0, 0, 1]])
    torch.testing.assert_close(sample["K"], expected_K)


def test_real_poses_are_relative_and_inverse(real):
    P = np.loadtxt(SCENES[0] / "poses.txt").reshape(-1, 3, 4)
    P = np.concatenate([P, np.tile([[[0, 0, 0, 1.0]]], (2, 1, 1))], axis=1)
    T_10 = real[0]["src_T_ref"][0].double()
    T_01 = real[1]["src_T_ref"][0].double()
    torch.testing.assert_close(T_10, torch.from_numpy(P[1] @ np.linalg.inv(P[0])), atol=1e-5, rtol=0)
    torch.testing.assert_close(T_10 @ T_01, torch.eye(4, dtype=torch.float64), atol=1e-5, rtol=0)


@pytest.mark.parametrize("index", range(4))
def test_real_gt_warp_lines_up_the_views(real, index):
    sample = real[index]
    src, depth, K, T = sample["src_images"][0], sample["depth"], sample["K"], sample["src_T_ref"][0]
    warped, valid = warp_to_reference(src, depth, K, T)
    assert valid.float().mean() > 0.5
    aligned = mean_abs_error(warped, sample["ref_image"], valid)
    unwarped = mean_abs_error(src, sample["ref_image"], valid)
    assert aligned < 0.7 * unwarped
    # the ground truth is a sharp optimum: scaled depth or the inverse pose align worse
    for wrong_depth, wrong_pose in ((depth * 0.7, T), (depth * 1.4, T), (depth, torch.linalg.inv(T))):
        w, v = warp_to_reference(src, wrong_depth, K, wrong_pose)
        assert mean_abs_error(w, sample["ref_image"], v & valid) > 1.15 * aligned


def test_png_frames_labels_and_nas_normals(synthetic):
    dataset = DemonDataset(synthetic, "train")
    assert len(dataset) == 4 and dataset.num_sources is None
    sample = dataset[0]
    assert sample["src_images"].shape == (3, 3, 96, 128)
    assert sample["labels"].dtype == torch.uint8 and sample["labels"].shape == (1, 96, 128)
    points = backproject(sample["depth"][None], sample["K"][None])[0]
    assert ((sample["normal"] * points).sum(0) < 0).all()
    torch.testing.assert_close(sample["normal"].norm(dim=0), torch.ones(96, 128), atol=1e-3, rtol=0)
    for s in range(3):
        warped, valid = warp_to_reference(sample["src_images"][s], sample["depth"], sample["K"],
                                          sample["src_T_ref"][s])
        assert mean_abs_error(warped, sample["ref_image"], valid) < 0.02


def test_nas_normals_of_either_sign_decode_facing_the_camera(synthetic, tmp_path):
    scene = tmp_path / "scene_00000"
    shutil.copytree(synthetic / "scene_00000", scene)
    exact = DemonDataset([synthetic / "scene_00000"])[0]["normal"]
    flipped = exact.clone()
    flipped[:, :, ::2] *= -1                   # NAS files carry no sign convention
    flipped[:, :5, :5] = 0                     # and zeros for "no normal"
    write_nas_normal(nas_normal_path(scene, "0000"), flipped)
    with pytest.warns(UserWarning, match="3 of 4 samples have no normal file"):
        decoded = DemonDataset([scene])[0]["normal"]
    assert (decoded[:, :5, :5] == 0).all()
    assert angle_degrees(decoded, exact)[5:, 5:].max() < 0.2


def test_written_nas_normals_decode_to_themselves_both_ways(synthetic, tmp_path):
    sample = DemonDataset([synthetic / "scene_00001"])[0]
    exact, K = sample["normal"], sample["K"]
    path = tmp_path / "0000_normal.npy"
    write_nas_normal(path, exact)
    # the release's encoding: its loader's 1 - 2 x is the normal
    np.testing.assert_array_equal(np.load(path),
                                  ((1 - exact.permute(1, 2, 0).numpy()) / 2).astype(np.float16))
    size = tuple(exact.shape[1:])
    camera = read_nas_normal(path, K, size)
    nas = read_nas_normal(path, K, size, decoding="nas")
    known = exact.norm(dim=0) > 0
    assert known.float().mean() > 0.5
    assert angle_degrees(camera, exact)[known].max() < 0.2
    # NAS's loader also sets n_z = -|n_z|: where n_z < 0 already, it is the normal itself
    away = known & (exact[2] < -0.05)
    assert away.float().mean() > 0.5
    torch.testing.assert_close(nas[:, away], exact[:, away], atol=2e-3, rtol=0)


def test_num_sources_picks_the_best_views(synthetic):
    dataset = DemonDataset(synthetic, "train", num_sources=2)
    sample = dataset[1]
    assert sample["src_images"].shape[0] == 2
    all_sources = DemonDataset(synthetic, "train")[1]
    # the chosen ones are among the scene's other frames, with their poses
    chosen = [int(torch.nonzero((all_sources["src_T_ref"] - T).abs().amax((1, 2)) < 1e-6)[0])
              for T in sample["src_T_ref"]]
    assert len(set(chosen)) == 2
    torch.testing.assert_close(sample["src_images"], all_sources["src_images"][chosen])
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=3)))
    assert batch["src_images"].shape == (3, 2, 3, 96, 128)
    assert batch["K"].shape == (3, 3, 3)


def test_nan_pose_is_skipped_with_a_warning(synthetic, tmp_path):
    scene = tmp_path / "scene_00000"
    shutil.copytree(synthetic / "scene_00000", scene)
    lines = (scene / "poses.txt").read_text().splitlines()
    lines[2] = " ".join(["nan"] * 12)
    (scene / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match="frame 0002 has a non-finite pose"):
        dataset = DemonDataset([scene])
    assert len(dataset) == 3
    assert all(torch.isfinite(dataset[i]["src_T_ref"]).all() for i in range(3))
    assert dataset[0]["src_images"].shape[0] == 2


def test_bad_scenes_raise_naming_the_file(synthetic, tmp_path):
    scene = tmp_path / "scene_00000"
    shutil.copytree(synthetic / "scene_00000", scene)
    (scene / "poses.txt").write_text("\n".join((scene / "poses.txt").read_text().splitlines()[:3]))
    with pytest.raises(ValueError, match="poses.txt: 3 poses for 4 frames"):
        DemonDataset([scene])
    shutil.copy(synthetic / "scene_00000" / "poses.txt", scene / "poses.txt")

    np.save(scene / "0000.npy", np.ones((10, 10), np.float32))
    with pytest.raises(ValueError, match="0000.npy: depth of shape"):
        DemonDataset([scene])[0]
    (scene / "0000.npy").unlink()
    with pytest.raises(FileNotFoundError, match="0000.npy"):
        DemonDataset([scene])[0]
    (scene / "cam.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="cam.txt"):
        DemonDataset([scene])
    with pytest.raises(FileNotFoundError, match="val.txt"):
        DemonDataset(synthetic, "val")


def test_unequal_source_counts_need_num_sources(synthetic, tmp_path):
    for name in ("scene_00000", "scene_00001"):
        shutil.copytree(synthetic / name, tmp_path / name)
    for suffix in (".png", ".npy", "_labels.npy"):
        (tmp_path / "scene_00001" / f"0003{suffix}").unlink()
    poses = (tmp_path / "scene_00001" / "poses.txt").read_text().splitlines()[:3]
    (tmp_path / "scene_00001" / "poses.txt").write_text("\n".join(poses))
    scenes = [tmp_path / "scene_00000", tmp_path / "scene_00001"]
    with pytest.raises(ValueError, match="num_sources"):
        DemonDataset(scenes)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(DemonDataset(scenes, num_sources=2)) == 7


def _copy_scene(synthetic, dest):
    shutil.copytree(synthetic / "scene_00000", dest)
    return dest


def test_scene_lists_may_not_leave_the_root(synthetic, tmp_path):
    from nassd.data.datasets import build_dataset

    root = tmp_path / "data"
    _copy_scene(synthetic, root / "scene_00000")
    victim = _copy_scene(synthetic, tmp_path / "victim" / "scene")
    for entry in ("../victim/scene", str(victim), "scene_00000/../../victim/scene"):
        (root / "train.txt").write_text(f"scene_00000\n\n{entry}\n")
        expected = f"train.txt:3: entry '{entry}' leaves {root}"
        with pytest.raises(ValueError, match=expected):
            DemonDataset(root, "train")
        with pytest.raises(ValueError, match=expected):
            build_dataset("demon", root, "train")
    (root / "train.txt").write_text("./scene_00000\nscene_00000/../scene_00000\n")
    assert len(DemonDataset(root, "train", num_sources=2)) == 8   # inside the root: read


def test_negative_focal_length_and_skew_are_refused(synthetic, tmp_path):
    scene = _copy_scene(synthetic, tmp_path / "scene")
    K = np.loadtxt(scene / "cam.txt")
    for change, match in (((0, 0), "focal lengths must be positive pixels, got fx=-"),
                          ((1, 1), "focal lengths must be positive pixels"),
                          ((0, 1), r"K must be \[\[fx,0,cx\],\[0,fy,cy\],\[0,0,1\]\]")):
        bad = K.copy()
        bad[change] = -K[0, 0] if change[0] == change[1] else 3.0
        np.savetxt(scene / "cam.txt", bad)
        with pytest.raises(ValueError, match=f"cam.txt: {match}"):
            DemonDataset([scene])


@pytest.mark.parametrize("change", ["zeros", "scaled", "reflected"])
def test_a_pose_that_is_not_rigid_names_the_file_and_frame(synthetic, tmp_path, change):
    scene = _copy_scene(synthetic, tmp_path / "scene")
    poses = np.loadtxt(scene / "poses.txt")
    P = poses[2].reshape(3, 4)
    if change == "zeros":
        P[:] = 0          # singular: np.linalg.inv fails at the first sample that needs it
    elif change == "scaled":
        P[:, :3] *= 1000
    else:
        P[0] *= -1
    np.savetxt(scene / "poses.txt", poses)
    with pytest.raises(ValueError, match="poses.txt: frame 0002: not a rigid pose"):
        DemonDataset([scene])


def test_negative_depth_warns_with_its_share(synthetic, tmp_path):
    scene = _copy_scene(synthetic, tmp_path / "scene")
    depth = np.load(scene / "0000.npy")
    depth[:24] = -depth[:24]                                 # 24 of 96 rows: 25%
    np.save(scene / "0000.npy", depth)
    dataset = DemonDataset([scene])
    with pytest.warns(UserWarning, match=r"0000.npy: 25.0% of the pixels have negative depth; "
                                         "they count as unknown"):
        sample = dataset[0]
    assert (sample["depth"][0, :24] == 0).all() and (sample["depth"][0, 24:] > 0).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dataset[1]                                           # no warning without negative depth
