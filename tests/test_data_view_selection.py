import math

import pytest
import torch

from nassd.data.view_selection import (baseline_angle_weight, baseline_angles, points_from_depth,
                                       select_source_views, view_score)

K = torch.tensor([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
SIZE = (96, 128)
TARGET = torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64)


def camera_looking_at(center, target=TARGET):
    """src_T_ref of a camera at ``center`` (reference coordinates) looking at ``target``, y down."""
    z = target - center
    z = z / z.norm()
    x = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ center
    return T


def sideways(theta_deg):
    """A camera as far from TARGET as the reference, its ray to TARGET theta from the reference's."""
    a = math.radians(theta_deg)
    return torch.tensor([5.0 * math.sin(a), 0.0, 5.0 - 5.0 * math.cos(a)], dtype=torch.float64)


def scene_points():
    g = torch.linspace(-0.5, 0.5, 11, dtype=torch.float64)
    y, x = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([x.ravel(), y.ravel(), torch.full((121,), 5.0, dtype=torch.float64)], 1)


def test_weight_is_the_piecewise_gaussian():
    theta = torch.tensor([3.0, 5.0, 7.0, 25.0])
    expected = torch.tensor([math.exp(-2.0), 1.0, math.exp(-4 / 200), math.exp(-400 / 200)])
    torch.testing.assert_close(baseline_angle_weight(theta), expected)
    assert baseline_angle_weight(torch.tensor(4.0)) < baseline_angle_weight(torch.tensor(8.0))


def test_baseline_angle_of_a_constructed_rig():
    angles = baseline_angles(TARGET[None], camera_looking_at(sideways(12.0)))
    torch.testing.assert_close(angles, torch.tensor([12.0], dtype=torch.float64))


def test_selection_prefers_five_degrees_and_punishes_tiny_baselines():
    thetas = [0.5, 40.0, 15.0, 5.0, 2.0]
    poses = torch.stack([camera_looking_at(sideways(t)) for t in thetas])
    order = select_source_views(scene_points(), poses, 5, K, SIZE)
    # G: 5 deg -> 1, 15 -> 0.61, 40 -> 0.002, 2 -> 0.011, 0.5 -> 4e-5
    assert [thetas[i] for i in order] == [5.0, 15.0, 2.0, 40.0, 0.5]
    assert select_source_views(scene_points(), poses, 2, K, SIZE).tolist() == [3, 2]


def test_points_out_of_view_or_behind_do_not_count():
    points = scene_points()
    good = camera_looking_at(sideways(5.0))
    away = camera_looking_at(sideways(5.0), target=sideways(5.0) - TARGET)  # looks backwards
    assert view_score(points, away) == 0
    # looking past the points: they fall outside a small image but still count without K
    aside = camera_looking_at(sideways(5.0), target=torch.tensor([4.0, 0.0, 5.0], dtype=torch.float64))
    assert view_score(points, aside, K, SIZE) < 0.1 * view_score(points, good, K, SIZE)
    torch.testing.assert_close(view_score(points, aside), view_score(points, good), rtol=0.05, atol=0)


def test_points_from_depth_and_errors():
    depth = torch.full((1, 96, 128), 2.0)
    depth[:, :48] = 0.0
    points = points_from_depth(depth, K.float(), max_points=100)
    assert 0 < len(points) <= 100
    assert (points[:, 2] == 2.0).all() and (points[:, 1] >= 0).all()   # only the valid bottom half
    poses = torch.eye(4).expand(2, 4, 4)
    with pytest.raises(ValueError, match="cannot choose 3"):
        select_source_views(points, poses, 3)
    with pytest.raises(ValueError, match="src_T_refs"):
        select_source_views(points, torch.eye(4), 1)
