"""Fusion of depth maps: ground-truth maps give points on the true surfaces, a wrong map drops
out."""
import numpy as np
import pytest
import torch

from nassd.pictures.cloud_preview import render_cloud_preview
from nassd.data.synthetic.cameras import random_intrinsics
from nassd.data.synthetic.dataset import random_scene, random_views
from nassd.mvs.fusion import check_consistency, fuse_depth_maps
from nassd.data.ply import read_ply, write_ply

VIEWS, HEIGHT, WIDTH = 4, 61, 81


@pytest.fixture
def scene(fresh_seed):
    """A random room seen by four views: the scene and its stacked renders."""
    rng = np.random.default_rng(fresh_seed)
    scene = random_scene(rng)
    K = random_intrinsics(rng, HEIGHT, WIDTH)
    frames = random_views(scene, rng, K, VIEWS, HEIGHT, WIDTH)
    return scene, {
        "depths": torch.from_numpy(np.stack([f["depth"] for f in frames])).double(),
        "K": torch.from_numpy(K).expand(VIEWS, 3, 3).clone(),
        "poses": torch.from_numpy(np.stack([f["P"] for f in frames])),
        "images": torch.from_numpy(np.stack([f["image"] for f in frames])).permute(0, 3, 1, 2)
                  .double() / 255,
        "normals": torch.from_numpy(np.stack([f["normal"] for f in frames])),
    }


def others(count):
    return [[j for j in range(count) if j != i] for i in range(count)]


def surface_error(scene, cloud, poses):
    """Per fused point, |distance to the surface along the ray from its camera| / z-depth."""
    view = np.repeat(np.arange(len(cloud.kept)), [k.sum() for k in cloud.kept])
    errors = np.empty(len(cloud.points))
    for v in range(len(cloud.kept)):
        P = poses[v].numpy()
        center = -P[:3, :3].T @ P[:3, 3]
        points = cloud.points[view == v].astype(np.float64)
        rays = points - center
        distance = np.linalg.norm(rays, axis=1)
        hit = np.min([p.distance(center, rays / distance[:, None]) for p in scene.primitives], 0)
        errors[view == v] = np.abs(hit - distance) / (points @ P[2, :3] + P[2, 3])
    return errors


def test_ground_truth_depth_fuses_onto_the_surfaces(scene):
    scene, views = scene
    cloud = fuse_depth_maps(views["depths"], views["K"], views["poses"], views["images"],
                            others(VIEWS), normals=views["normals"], min_views=2)
    assert len(cloud.points) > 0.15 * VIEWS * HEIGHT * WIDTH
    errors = surface_error(scene, cloud, views["poses"])
    # within 0.5% of the depth; the few worst (blends at edges) within the 1% agreement
    assert np.percentile(errors, 99) < 0.005 and errors.max() < 0.01
    # normals are unit vectors in world coordinates, colours the reference pixels'
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-5)
    first = cloud.kept[0]
    expected = (views["images"][0].permute(1, 2, 0)[torch.from_numpy(first)] * 255).round()
    np.testing.assert_array_equal(cloud.colors[:first.sum()], expected.numpy().astype(np.uint8))


def test_a_corrupted_depth_map_is_dropped(scene):
    scene, views = scene
    depths = views["depths"].clone()
    depths[2] *= 1.04                                  # a wrong scale: 4% off everywhere
    cloud = fuse_depth_maps(depths, views["K"], views["poses"], views["images"],
                            others(VIEWS), min_views=2)
    assert cloud.kept[2].mean() < 0.01
    # The other views keep what they keep when fused without view 2 (how much that is depends
    # on the random cameras' overlap): the wrong map takes nothing from them.
    good = [0, 1, 3]
    alone = fuse_depth_maps(depths[good], views["K"][good], views["poses"][good],
                            views["images"][good], others(len(good)), min_views=2)
    for v, kept_alone in zip(good, alone.kept):
        assert kept_alone.mean() > 0.02
        assert cloud.kept[v].mean() >= 0.95 * kept_alone.mean(), v
    errors = surface_error(scene, cloud, views["poses"])
    assert np.percentile(errors, 99) < 0.005 and errors.max() < 0.01


def test_agreement_thresholds(scene):
    _, views = scene
    depth, K = views["depths"][0], views["K"][0]
    T = views["poses"][1] @ torch.linalg.inv(views["poses"][0])
    # How much of view 0 the ground truth of view 1 confirms depends on the random cameras'
    # overlap and occlusions (13-85% over 300 seeds): the bounds are relative to it. Inside the
    # 1% depth threshold the same pixels agree; 3% off, only chance coincidences do.
    def agreement(scale):
        return check_consistency(depth * scale, K, views["depths"][1], K, T)[0].double().mean()
    overlap = agreement(1.0)
    assert overlap > 0.05
    assert agreement(1.004) >= 0.95 * overlap
    assert agreement(1.03) <= 0.02 * overlap
    # the agreeing source points are the reference's own points, back in its frame
    agree, back = check_consistency(depth, K, views["depths"][1], K, T)
    relative = (back[2] - depth).abs() / depth
    assert relative[agree].max() < 0.01
    holes = depth.clone()
    holes[:, ::2] = 0
    agree, _ = check_consistency(holes, K, holes, K, torch.eye(4, dtype=torch.float64))
    assert not agree[:, ::2].any()


def test_bad_arguments_are_named(scene):
    _, views = scene
    with pytest.raises(ValueError, match="sources"):
        fuse_depth_maps(views["depths"], views["K"], views["poses"], views["images"], [[1]])
    with pytest.raises(ValueError, match="images"):
        fuse_depth_maps(views["depths"], views["K"], views["poses"], views["images"][:, :, 1:],
                        others(VIEWS))


def test_ply_and_preview_are_written(tmp_path, fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    points = (rng.normal(size=(500, 3)) + [0, 0, 4]).astype(np.float32)
    colors = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    normals = rng.normal(size=(500, 3)).astype(np.float32)
    ply = read_ply(write_ply(tmp_path / "c.ply", points, colors, normals))
    np.testing.assert_array_equal(np.stack([ply["x"], ply["y"], ply["z"]], 1), points)
    np.testing.assert_array_equal(np.stack([ply["nx"], ply["ny"], ply["nz"]], 1), normals)
    np.testing.assert_array_equal(np.stack([ply["red"], ply["green"], ply["blue"]], 1), colors)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ply"]      # no temporary left
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [-0.2, 0.0, 0.2]
    from PIL import Image
    with Image.open(render_cloud_preview(tmp_path / "p.png", points, colors, poses)) as picture:
        rgb = np.asarray(picture.convert("RGB"))
    assert rgb.shape[0] > 200 and rgb.std() > 5         # not a blank canvas
