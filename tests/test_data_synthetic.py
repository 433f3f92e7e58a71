import numpy as np
import pytest
import torch

from data_helpers import angle_degrees, smooth_interior, warp_to_reference
from nassd.data.demon import DemonDataset
from nassd.data.geometry import backproject, is_rigid
from nassd.data.normals import normals_from_depth
from nassd.data.sample import LABEL_PLANAR, LABEL_TEXTURELESS
from nassd.data.synthetic.dataset import TEXTURE_STYLES, write_synthetic_dataset

H, W = 120, 160


@pytest.fixture(scope="module", params=TEXTURE_STYLES)
def textures(request):
    return request.param


@pytest.fixture(scope="module")
def root(tmp_path_factory, textures):
    root = tmp_path_factory.mktemp(f"synth_{textures}")
    write_synthetic_dataset(root, num_scenes=3, views_per_scene=3, height=H, width=W, seed=7,
                            textures=textures)
    return root


@pytest.fixture(scope="module")
def samples(root):
    dataset = DemonDataset([root / f"scene_{k:05d}" for k in range(3)])
    return [dataset[i] for i in range(len(dataset))]


def test_layout_and_formats(root, textures):
    assert (root / "train.txt").read_text().split() == ["scene_00000", "scene_00001"]
    assert (root / "test.txt").read_text().split() == ["scene_00002"]
    scene = root / "scene_00000"
    depth = np.load(scene / "0000.npy")
    assert depth.shape == (H, W) and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth > 0.3).all()
    labels = np.load(scene / "0000_labels.npy")
    assert labels.dtype == np.uint8 and labels.shape == (H, W) and labels.max() <= 3
    normal = np.load(root / "new_normals" / "scene_00000" / "0000_normal.npy")
    assert normal.dtype == np.float16 and normal.shape == (H, W, 3)
    assert ((normal >= 0) & (normal <= 1)).all()
    K = np.loadtxt(scene / "cam.txt")
    assert K.shape == (3, 3) and K[0, 1] == 0 and K[2].tolist() == [0, 0, 1]
    poses = np.loadtxt(scene / "poses.txt")
    assert poses.shape == (3, 12)
    for P in poses.reshape(3, 3, 4):
        assert is_rigid(np.vstack([P, [0, 0, 0, 1]]), atol=1e-9)
    centers = np.stack([-P[:, :3].T @ P[:, 3] for P in poses.reshape(3, 3, 4)])
    baselines = np.linalg.norm(centers[1:] - centers[0], axis=1)
    if textures == "solid":                   # a rig around the first view
        assert all(0.1 <= b <= 0.35 + 1e-9 for b in baselines)
    else:                                     # a path of equal steps (DeMoN-like baselines)
        assert 0.05 - 1e-9 <= baselines[0] <= 1.2 + 1e-9
        assert baselines[1] == pytest.approx(2 * baselines[0])


def test_deterministic_by_seed(root, textures, tmp_path):
    # two scenes in two processes give the files one process writes
    write_synthetic_dataset(tmp_path / "a", num_scenes=2, views_per_scene=3, height=H, width=W,
                            seed=7, textures=textures, workers=2 if textures == "photo" else 1)
    write_synthetic_dataset(tmp_path / "b", num_scenes=1, views_per_scene=3, height=H, width=W,
                            seed=8, textures=textures)
    for name in ("0000.png", "0001.npy", "poses.txt", "cam.txt"):
        assert (tmp_path / "a" / "scene_00000" / name).read_bytes() == \
            (root / "scene_00000" / name).read_bytes()
        assert (tmp_path / "b" / "scene_00000" / name).read_bytes() != \
            (root / "scene_00000" / name).read_bytes()


def test_region_labels_cover_planar_textureless_and_curved(samples):
    labels = torch.cat([s["labels"].flatten() for s in samples])
    assert (labels & LABEL_PLANAR).any() and (labels & LABEL_TEXTURELESS).any()
    for s in samples:
        textureless = (s["labels"][0] & LABEL_TEXTURELESS) > 0
        planar = (s["labels"][0] & LABEL_PLANAR) > 0
        interior = smooth_interior(s["depth"], s["normal"], window=3, max_angle=0.01)
        # constant colour on a flat textureless region: neighbours equal the pixel
        flat = textureless & interior
        if flat.any():
            dx = (s["ref_image"][:, :, 1:] - s["ref_image"][:, :, :-1]).abs().amax(0)
            assert dx[flat[:, 1:] & flat[:, :-1]].max() < 1.5 / 255
        assert planar[textureless].all(), "textureless regions are planes"


def test_normals_from_depth_match_the_exact_normals(samples):
    errors = []
    for s in samples[::3]:                      # one view of each scene
        estimate = normals_from_depth(s["depth"], s["K"])
        interior = smooth_interior(s["depth"], s["normal"])
        errors.append(angle_degrees(estimate, s["normal"])[interior])
    errors = torch.cat(errors)
    assert len(errors) > 0.5 * 3 * H * W
    assert errors.mean() < 1.0


def test_views_are_consistent_under_the_gt_warp(root, textures):
    dataset = DemonDataset([root / f"scene_{k:05d}" for k in range(3)])
    for index in range(len(dataset)):
        s = dataset[index]
        scene, ref, sources = dataset.samples[index]
        points = backproject(s["depth"][None], s["K"][None])[0].reshape(3, -1)
        for k, j in enumerate(sources):
            T = s["src_T_ref"][k]
            warped, valid = warp_to_reference(s["src_images"][k], s["depth"], s["K"], T)
            assert valid.float().mean() > 0.4
            # geometry: the source's own depth at the projection is the projected point's z,
            # except where the point is occluded in the source
            src_depth = torch.from_numpy(np.load(scene.path / f"{scene.frames[j]}.npy"))[None]
            seen_depth, _ = warp_to_reference(src_depth, s["depth"], s["K"], T)
            z = (T[:3, :3] @ points + T[:3, 3:])[2].reshape(H, W)
            visible = valid & ((seen_depth[0] - z).abs() < 0.01 * z)
            # photographed scenes hold more objects and longer baselines: more occlusion
            assert visible.sum() > (0.85 if textures == "solid" else 0.7) * valid.sum()
            # photometry: visible pixels line up; sharp texture edges leave some outliers
            error = (warped - s["ref_image"]).abs().amax(0)
            assert error[visible].median() < 0.01
            assert (error[visible] < 0.05).float().mean() > 0.85
            unwarped = (s["src_images"][k] - s["ref_image"]).abs().amax(0)
            assert error[visible].mean() < 0.5 * unwarped[visible].mean()


def test_photographs_carry_more_high_frequency_energy_than_solid_textures(tmp_path):
    # Energy of the 3x3 Laplacian of the grey image over textured pixels, 6 views per style.
    laplacian = torch.tensor([[0.0, 1, 0], [1, -4, 1], [0, 1, 0]])[None, None]
    energy = {}
    for style in TEXTURE_STYLES:
        write_synthetic_dataset(tmp_path / style, num_scenes=2, views_per_scene=3, height=H,
                                width=W, seed=11, textures=style)
        dataset = DemonDataset([tmp_path / style / f"scene_{k:05d}" for k in range(2)])
        values = []
        for s in (dataset[i] for i in range(len(dataset))):
            grey = s["ref_image"].mean(0)[None, None]
            high = torch.nn.functional.conv2d(grey, laplacian)[0, 0]
            textured = (s["labels"][0, 1:-1, 1:-1] & LABEL_TEXTURELESS) == 0
            values.append(high[textured] ** 2)
        energy[style] = float(torch.cat(values).mean())
    assert energy["photo"] > 2 * energy["solid"], energy


def test_bad_arguments():
    with pytest.raises(ValueError, match="views_per_scene"):
        write_synthetic_dataset("/nonexistent", num_scenes=1, views_per_scene=1)
    with pytest.raises(ValueError, match="textures"):
        write_synthetic_dataset("/nonexistent", num_scenes=1, textures="marble")
