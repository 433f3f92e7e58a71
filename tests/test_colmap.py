"""COLMAP models: pycolmap-written models read back to the poses and intrinsics they were made
from, the conversion lines up real images like the DeMoN poses, and bad models are named."""

import numpy as np
import pycolmap
import pytest
import torch

from colmap_helpers import write_colmap_model
from data_helpers import mean_abs_error, warp_to_reference
from sample_data import MVS_SCENE, SUN3D_SCENE
from nassd.mvs.colmap import (ColmapViews, colmap_intrinsics, depth_range, load_views,
                              read_colmap_model, read_image_sizes, resample_to_intrinsics,
                              scene_depth_range, undistort_model, world_to_camera)
from nassd.data.demon import read_scene
from nassd.data.geometry import relative_pose
from nassd.data.io import write_rgb
from nassd.data.sample import load_image
from nassd.data.synthetic.cameras import look_at, random_rotation

SCENES = [MVS_SCENE, SUN3D_SCENE]


def random_model(rng, count=4, size=(37, 53)):
    """Cameras near the origin looking at points around (0, 5, 0): K, poses, points, names."""
    height, width = size
    K = np.array([[rng.uniform(40, 60), 0, rng.uniform(20, 30)],
                  [0, rng.uniform(40, 60), rng.uniform(14, 22)], [0, 0, 1.0]])
    poses = np.stack([look_at(np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)]),
                              np.array([0, 5.0, 0]) + rng.uniform(-0.3, 0.3, 3),
                              rng.uniform(-0.3, 0.3)) for _ in range(count)])
    points = rng.uniform(-1.5, 1.5, (200, 3)) + [0, 5, 0]
    return K, poses, points, [f"img_{i:02d}.png" for i in range(count)]


def touch_images(image_dir, names, size=(37, 53)):
    image_dir.mkdir(parents=True, exist_ok=True)
    for name in names:
        write_rgb(image_dir / name, np.zeros((*size, 3), np.uint8))


@pytest.mark.parametrize("text", [True, False], ids=["text", "binary"])
def test_a_pycolmap_model_reads_back_to_its_poses(tmp_path, fresh_seed, text):
    rng = np.random.default_rng(fresh_seed)
    K, poses, points, names = random_model(rng)
    model = write_colmap_model(tmp_path / "sparse", K, (37, 53), poses, points, names, text)
    touch_images(tmp_path / "images", names)
    views = read_colmap_model(model, tmp_path / "images")
    assert views.names == names and views.sizes.tolist() == [[37, 53]] * 4
    np.testing.assert_allclose(views.K, np.broadcast_to(K, (4, 3, 3)), atol=1e-9)
    np.testing.assert_allclose(views.poses, poses, atol=1e-9)
    for i in range(4):
        for j in range(4):
            np.testing.assert_allclose(relative_pose(views.poses[j], views.poses[i]),
                                       poses[j] @ np.linalg.inv(poses[i]), atol=1e-9)
        # each view sees exactly the points in front of it and inside its image
        cam = points @ poses[i, :3, :3].T + poses[i, :3, 3]
        uv = (cam @ K.T)[:, :2] / cam[:, 2:] + 0.5
        inside = (cam[:, 2] > 0) & (uv > 0).all(1) & (uv[:, 0] < 53) & (uv[:, 1] < 37)
        seen = {tuple(np.round(p, 9)) for p in views.points[views.visibility[i]]}
        assert seen == {tuple(np.round(p, 9)) for p in points[inside]}
        near, far = depth_range(views, i, (0, 100))
        assert near == pytest.approx(cam[inside, 2].min())
        assert far == pytest.approx(cam[inside, 2].max())


def test_qvec_is_w_x_y_z_and_principal_point_moves_by_half_a_pixel(tmp_path, fresh_seed):
    # A hand-written COLMAP 3.x text model: a quarter turn about z, qvec = (cos 45, 0, 0, sin 45).
    model = tmp_path / "sparse"
    model.mkdir()
    (model / "cameras.txt").write_text("1 PINHOLE 64 48 100 110 32 24\n"
                                       "2 SIMPLE_PINHOLE 64 48 90 30.5 20\n")
    h = np.sqrt(0.5)
    (model / "images.txt").write_text(
        f"1 {h} 0 0 {h} 1 2 3 1 a.png\n10 20 1\n"
        f"2 1 0 0 0 0 0 0 2 b.png\n15 25 1\n")
    (model / "points3D.txt").write_text("1 0.5 0.5 4 255 0 0 0.1 1 0 2 0\n")
    touch_images(tmp_path, ["a.png", "b.png"])
    views = read_colmap_model(model, tmp_path)
    np.testing.assert_allclose(views.poses[0], [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3],
                                                [0, 0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(views.K[0], [[100, 0, 31.5], [0, 110, 23.5], [0, 0, 1]])
    np.testing.assert_allclose(views.K[1], [[90, 0, 30], [0, 90, 19.5], [0, 0, 1]])
    # and world_to_camera agrees with pycolmap's quaternions (stored x, y, z, w) in general
    rng = np.random.default_rng(fresh_seed)
    for _ in range(5):
        R = random_rotation(rng)
        xyzw = pycolmap.Rotation3d(R).quat
        np.testing.assert_allclose(world_to_camera(np.roll(xyzw, 1), [0, 0, 0])[:3, :3], R,
                                   atol=1e-12)


@pytest.mark.parametrize("scene_dir", SCENES, ids=lambda p: p.name)
def test_converted_poses_line_up_real_images_as_the_demon_poses_do(tmp_path, scene_dir):
    scene = read_scene(scene_dir)
    depth0 = torch.from_numpy(np.load(scene_dir / "0000.npy")).float()[None]
    height, width = depth0.shape[-2:]
    v, u = np.mgrid[0:height:24, 0:width:24]
    z = depth0[0].numpy()[v, u]
    ok = np.isfinite(z) & (z > 0)
    rays = np.stack([u[ok], v[ok], np.ones(ok.sum())], 1) @ np.linalg.inv(scene.K).T
    points = (rays * z[ok, None] - scene.poses[0][:3, 3]) @ scene.poses[0][:3, :3]  # world
    model = write_colmap_model(tmp_path / "sparse", scene.K, (height, width), scene.poses,
                               points, [p.name for p in scene.images])
    views = read_colmap_model(model, scene_dir)
    K = torch.from_numpy(views.K[0]).float()
    ref, src = load_image(scene.images[0]), load_image(scene.images[1])
    errors = {}
    for name, P in (("colmap", views.poses), ("demon", scene.poses)):
        T = torch.from_numpy(relative_pose(P[1], P[0])).float()
        warped, valid = warp_to_reference(src, depth0, K, T)
        errors[name] = mean_abs_error(warped, ref, valid)
    assert errors["colmap"] == pytest.approx(errors["demon"], abs=1e-5)
    assert errors["colmap"] < 0.7 * mean_abs_error(src, ref, valid)


def test_bad_models_say_what_to_do(tmp_path, fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    K, poses, points, names = random_model(rng, count=3)
    touch_images(tmp_path / "images", names)
    with pytest.raises(FileNotFoundError, match="no such COLMAP model"):
        read_colmap_model(tmp_path / "nothing", tmp_path / "images")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a COLMAP model"):
        read_colmap_model(tmp_path / "empty", tmp_path / "images")
    no_points = write_colmap_model(tmp_path / "a", K, (37, 53), poses, points[:0], names)
    with pytest.raises(ValueError, match="no 3D points"):
        read_colmap_model(no_points, tmp_path / "images")
    single = write_colmap_model(tmp_path / "b", K, (37, 53), poses[:1], points, names[:1])
    with pytest.raises(ValueError, match="1 registered image.*at least 2"):
        read_colmap_model(single, tmp_path / "images")
    good = write_colmap_model(tmp_path / "c", K, (37, 53), poses, points, names)
    (tmp_path / "images" / names[1]).unlink()
    with pytest.raises(FileNotFoundError, match=f"1 of the model's 3 images.*{names[1]}"):
        read_colmap_model(good, tmp_path / "images")
    with pytest.raises(ValueError, match="SIMPLE_RADIAL has lens distortion: undistort"):
        colmap_intrinsics("SIMPLE_RADIAL", [50, 20, 20, 0.01])


def test_a_distorted_model_is_undistorted_to_pinhole(tmp_path, fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    K, poses, points, names = random_model(rng, count=2)
    K[1, 1] = K[0, 0]
    model = write_colmap_model(tmp_path / "sparse", K, (37, 53), poses, points, names,
                               camera_model="SIMPLE_RADIAL", extra_params=(0.05,))
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    for name in names:
        write_rgb(image_dir / name, rng.integers(0, 256, (37, 53, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="undistort"):
        read_colmap_model(model, image_dir)
    views = read_colmap_model(*undistort_model(model, image_dir, tmp_path / "undistorted"))
    # a mild barrel distortion: a pinhole camera of about the same focal length and centre
    np.testing.assert_allclose(views.K[0], K, rtol=0.15, atol=3)
    assert views.K[0][0, 1] == 0 and views.K[0][0, 0] == views.K[0][1, 1]
    np.testing.assert_allclose(views.poses, poses, atol=1e-9)
    assert all(p.is_file() for p in views.image_paths)


def test_pycolmap_is_quiet_unless_verbose(tmp_path, fresh_seed, capfd):
    rng = np.random.default_rng(fresh_seed)
    K, poses, points, names = random_model(rng, count=2)
    model = write_colmap_model(tmp_path / "sparse", K, (37, 53), poses, points, names,
                               camera_model="SIMPLE_RADIAL", extra_params=(0.05,))
    touch_images(tmp_path / "images", names)
    level = pycolmap.logging.minloglevel
    capfd.readouterr()
    undistort_model(model, tmp_path / "images", tmp_path / "quiet")
    assert capfd.readouterr().err == ""             # glog writes to the file descriptor
    undistort_model(model, tmp_path / "images", tmp_path / "loud", verbose=True)
    assert "Undistorting image [2/2]" in capfd.readouterr().err
    assert pycolmap.logging.minloglevel == level    # the level is restored


def test_unreadable_files_are_named_with_the_sizes_of_the_others(tmp_path):
    write_rgb(tmp_path / "a.png", np.zeros((37, 53, 3), np.uint8))
    write_rgb(tmp_path / "b.jpg", np.zeros((20, 30, 3), np.uint8))
    (tmp_path / "broken.jpg").write_text("a text file, not a photo")
    write_rgb(tmp_path / "whole.png", np.full((40, 40, 3), 7, np.uint8))
    (tmp_path / "cut.png").write_bytes((tmp_path / "whole.png").read_bytes()[:-20])
    (tmp_path / "notes.txt").write_text("not a photo name")
    sizes, unreadable = read_image_sizes(tmp_path)
    assert sizes == {"a.png": (37, 53), "b.jpg": (20, 30), "whole.png": (40, 40)}
    assert sorted(unreadable) == ["broken.jpg", "cut.png"]
    assert all(unreadable.values())


def test_views_of_several_sizes_load_at_one_size_each_K_following(tmp_path, fresh_seed):
    # One photo and a copy at 2/3 of its size, the camera scaled with it (pixel centres at
    # integers: c' = (c + 0.5) s - 0.5): at one network size both are the same view.
    rng = np.random.default_rng(fresh_seed)
    big = np.kron(rng.integers(0, 256, (12, 18, 3), dtype=np.uint8), np.ones((3, 3, 1), np.uint8))
    write_rgb(tmp_path / "big.png", big)
    write_rgb(tmp_path / "small.png", big[1::3, 1::3].repeat(2, 0).repeat(2, 1))
    K = np.array([[40.0, 0, 26.5], [0, 40, 17.5], [0, 0, 1]])
    small = K.copy()
    small[:2] *= 2 / 3
    small[:2, 2] += 0.5 * 2 / 3 - 0.5
    pose = np.eye(4)
    views = ColmapViews(["big.png", "small.png"], tmp_path, np.stack([K, small]),
                        np.array([[36, 54], [24, 36]]), np.stack([pose, pose]),
                        np.zeros((0, 3)), [np.zeros(0, np.int64)] * 2)
    images, K_net = load_views(views, (18, 27))
    torch.testing.assert_close(K_net[0], K_net[1], rtol=0, atol=1e-5)
    torch.testing.assert_close(K_net[0, 0, 0], torch.tensor(20.0))
    assert (images[0] - images[1]).abs().mean() < 0.02


def test_one_depth_range_for_every_view(tmp_path, fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    K, poses, points, names = random_model(rng)
    model = write_colmap_model(tmp_path / "sparse", K, (37, 53), poses, points, names)
    touch_images(tmp_path / "images", names)
    views = read_colmap_model(model, tmp_path / "images")
    pooled = np.concatenate([views.point_depths(i) for i in range(len(views))])
    pooled = pooled[pooled > 0]                      # the points in front of their camera
    assert scene_depth_range(views, (0, 100)) == pytest.approx((pooled.min(), pooled.max()))
    near, far = scene_depth_range(views)
    # the percentiles of all views' points pooled, not of one view's: one range for all
    assert (near, far) == pytest.approx(tuple(np.percentile(pooled, (1, 99))))
    per_view = np.array([depth_range(views, i) for i in range(len(views))])
    assert not np.allclose(per_view, (near, far)) and near < far


def test_resampling_to_other_intrinsics_is_the_pixel_homography(fresh_seed):
    g = torch.Generator().manual_seed(fresh_seed)
    image = torch.rand(3, 31, 45, generator=g, dtype=torch.float64)
    K = torch.tensor([[40.0, 0, 22], [0, 40, 15], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(resample_to_intrinsics(image, K, K, (31, 45)), image)
    # twice the focal length about the same centre: pixel (22 + 2a, 15 + 2b) shows (22 + a, 15 + b)
    K2 = torch.tensor([[80.0, 0, 22], [0, 80, 15], [0, 0, 1]], dtype=torch.float64)
    zoomed = resample_to_intrinsics(image, K, K2, (31, 45))
    torch.testing.assert_close(zoomed[:, 1:30:2, 0:45:2], image[:, 8:23, 11:34])
