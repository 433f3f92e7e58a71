import numpy as np
import pytest
import torch
from PIL import Image

from data_helpers import mean_abs_error, warp_to_reference
from nassd.data.io import write_png16
from nassd.data.scannet import ScanNetDataset
from nassd.data.synthetic.cameras import random_intrinsics
from nassd.data.synthetic.dataset import random_scene, random_views

H, W = 60, 80


def write_scannet_scene(scene_dir, views=4, lost=None):
    """Rendered views in the ScanNet export layout; colour at twice the depth resolution."""
    rng = np.random.default_rng(5)
    scene = random_scene(rng)
    K = random_intrinsics(rng, H, W)
    frames = random_views(scene, rng, K, views, H, W)
    K_color = K.copy()
    K_color[:2] *= 2
    color = [scene.render(K_color, f["P"], 2 * H, 2 * W)["image"] for f in frames]
    for folder in ("color", "depth", "pose", "intrinsic"):
        (scene_dir / folder).mkdir(parents=True)
    for i, frame in enumerate(frames):
        Image.fromarray(color[i]).save(scene_dir / "color" / f"{i}.jpg", quality=95)
        write_png16(scene_dir / "depth" / f"{i}.png", np.round(frame["depth"] * 1000).astype(np.uint16))
        world_T_camera = np.linalg.inv(frame["P"])
        if i == lost:
            world_T_camera[:] = -np.inf
        np.savetxt(scene_dir / "pose" / f"{i}.txt", world_T_camera)
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = K
    np.savetxt(scene_dir / "intrinsic" / "intrinsic_depth.txt", intrinsic)
    return K, [f["P"] for f in frames]


def test_scannet_sample_geometry(tmp_path):
    K, poses = write_scannet_scene(tmp_path / "scene0000_00")
    dataset = ScanNetDataset([tmp_path / "scene0000_00"], num_sources=2, frame_step=1)
    assert len(dataset) == 4
    sample = dataset[0]
    assert sample["ref_image"].shape == (3, H, W) and sample["src_images"].shape == (2, 3, H, W)
    torch.testing.assert_close(sample["K"], torch.from_numpy(K).float())
    for k in range(2):
        T = sample["src_T_ref"][k].double()
        matches = [j for j in range(1, 4)
                   if torch.allclose(T, torch.from_numpy(poses[j] @ np.linalg.inv(poses[0])), atol=1e-5)]
        assert len(matches) == 1
        warped, valid = warp_to_reference(sample["src_images"][k], sample["depth"], sample["K"],
                                          sample["src_T_ref"][k])
        unwarped = mean_abs_error(sample["src_images"][k], sample["ref_image"], valid)
        assert mean_abs_error(warped, sample["ref_image"], valid) < 0.5 * unwarped


def test_lost_tracking_is_skipped(tmp_path):
    write_scannet_scene(tmp_path / "scene0000_00", lost=2)
    with pytest.warns(UserWarning, match="pose/2.txt: non-finite pose"):
        dataset = ScanNetDataset([tmp_path / "scene0000_00"], num_sources=2, frame_step=1)
    assert len(dataset) == 3
    for i in range(3):
        assert torch.isfinite(dataset[i]["src_T_ref"]).all()
    with pytest.raises(FileNotFoundError, match="color"):
        ScanNetDataset([tmp_path / "missing"])
