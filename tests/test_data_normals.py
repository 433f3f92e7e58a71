import math

import pytest
import torch

from data_helpers import angle_degrees
from nassd.data.geometry import backproject, pixel_grid
from nassd.data.normals import normals_from_depth

H, W = 120, 160
K = torch.tensor([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def rays():
    return torch.linalg.solve(K, pixel_grid(H, W, torch.float64).reshape(3, -1)).reshape(3, H, W)


def plane_depth(normal, point):
    """Z of the plane n . (X - X0) = 0 along every ray r = K^-1 (u, v, 1) (r_z = 1)."""
    r = rays()
    return ((normal @ point) / torch.einsum("c,chw->hw", normal, r))[None]


def tilted(angle_deg, axis):
    """Unit normal facing the camera (-z) tilted by angle about the x or y axis."""
    a = math.radians(angle_deg)
    if axis == "x":
        return torch.tensor([0.0, math.sin(a), -math.cos(a)], dtype=torch.float64)
    return torch.tensor([math.sin(a), 0.0, -math.cos(a)], dtype=torch.float64)


@pytest.mark.parametrize("angle,axis", [(0, "x"), (30, "x"), (-45, "y"), (60, "y"), (70, "x")])
def test_planes_at_several_angles(angle, axis):
    n = tilted(angle, axis)
    depth = plane_depth(n, torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)).float()
    depth = torch.where(depth > 0, depth, 0.0)       # a steep plane can pass behind the camera
    estimate = normals_from_depth(depth, K.float())
    # Away from the edges: the window lies in the image, in front, seen less than 80 deg oblique.
    r = rays()
    seen = -torch.einsum("c,chw->hw", n, r) / r.norm(dim=0) > math.cos(math.radians(80))
    seen = -torch.nn.functional.max_pool2d(-seen[None].double(), 7, 1, 3)[0] > 0
    seen[:3], seen[-3:], seen[:, :3], seen[:, -3:] = False, False, False, False
    assert seen.sum() > 0.3 * H * W
    error = angle_degrees(estimate, n.float()[:, None, None].expand(3, H, W))[seen]
    assert error.mean() < 1.0
    assert error.max() < 1.0
    points = backproject(depth[None], K.float()[None])[0]
    assert ((estimate * points).sum(0)[seen] < 0).all(), "normals must face the camera"
    torch.testing.assert_close(estimate.norm(dim=0)[seen], torch.ones(int(seen.sum())))


def test_sphere_away_from_the_silhouette():
    center, radius = torch.tensor([0.2, -0.1, 4.0], dtype=torch.float64), 1.5
    r = rays().reshape(3, -1)
    # |Z r - c|^2 = radius^2, nearest root
    a, b = (r * r).sum(0), (r * center[:, None]).sum(0)
    disc = b * b - a * (center @ center - radius ** 2)
    z = torch.where(disc > 0, (b - disc.clamp(min=0).sqrt()) / a, torch.zeros_like(a))
    exact = (r * z - center[:, None]) / radius
    depth = z.reshape(1, H, W).float()
    estimate = normals_from_depth(depth, K.float())
    exact = exact.reshape(3, H, W).float()

    # away from the silhouette: the surface is not grazing (within 60 deg of the ray)
    facing = -(exact * r.reshape(3, H, W).float()).sum(0) / r.reshape(3, H, W).float().norm(dim=0)
    interior = (depth[0] > 0) & (facing > math.cos(math.radians(60)))
    assert interior.sum() > 2000
    assert angle_degrees(estimate, exact)[interior].mean() < 1.0
    assert (estimate[:, depth[0] == 0] == 0).all(), "no depth -> zero normal"


def test_depth_edges_do_not_mix_surfaces():
    # a near fronto-parallel board in front of a far wall: the threshold keeps them apart
    depth = torch.full((1, H, W), 6.0)
    depth[:, :, : W // 2] = 2.0
    estimate = normals_from_depth(depth, K.float())
    expected = torch.tensor([0.0, 0.0, -1.0])[:, None, None].expand(3, H, W)
    assert angle_degrees(estimate, expected).max() < 1e-3


def test_invalid_and_isolated_pixels_give_zero():
    depth = torch.full((1, H, W), 2.0)
    depth[:, 40:80, 40:80] = float("nan")
    depth[:, 0:H, 100] = 0.0
    depth[:, 10:12, 10:12] = float("inf")
    isolated = torch.zeros(1, H, W)
    isolated[:, 60, 60] = 2.0
    isolated[:, 62, 63] = 2.0
    for d in (depth, isolated):
        estimate = normals_from_depth(d, K.float())
        invalid = ~(torch.isfinite(d[0]) & (d[0] > 0))
        assert (estimate[:, invalid] == 0).all()
        assert torch.isfinite(estimate).all()
    assert (normals_from_depth(isolated, K.float()) == 0).all(), "2 points are fewer than 10"
    assert (normals_from_depth(depth, K.float())[2, 20, 20] + 1).abs() < 1e-5


def test_batched_with_per_sample_intrinsics():
    n = tilted(40, "y")
    depth = plane_depth(n, torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)).float()
    K2 = K.clone()
    K2[:2] *= 0.5          # the same depth map read with other intrinsics is another surface
    batch = normals_from_depth(torch.stack([depth, depth]), torch.stack([K, K2]).float())
    assert batch.shape == (2, 3, H, W)
    torch.testing.assert_close(batch[0], normals_from_depth(depth, K.float()))
    torch.testing.assert_close(batch[1], normals_from_depth(depth, K2.float()))
    assert angle_degrees(batch[0], batch[1])[10:-10, 10:-10].mean() > 5


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="depth"):
        normals_from_depth(torch.ones(2, H, W), K)
    with pytest.raises(ValueError, match="K"):
        normals_from_depth(torch.ones(2, 1, H, W), torch.eye(3).expand(3, 3, 3))
    with pytest.raises(ValueError, match="window"):
        normals_from_depth(torch.ones(1, H, W), K, window=4)
