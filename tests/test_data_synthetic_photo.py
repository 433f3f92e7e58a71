import numpy as np
import pytest
import torch

from data_helpers import warp_to_reference
from nassd.data.geometry import is_rigid
from nassd.data.synthetic.photo import LAYOUTS, random_photo_scene, render_sequence


def test_render_sequence_is_a_posed_path_with_exact_depth():
    seq = render_sequence(3, views=3, height=96, width=128, step=0.2)
    assert seq["images"].shape == (3, 96, 128, 3) and seq["images"].dtype == np.uint8
    assert seq["depths"].shape == (3, 96, 128) and seq["normals"].shape == (3, 3, 96, 128)
    assert seq["labels"].shape == (3, 96, 128) and seq["K"].shape == (3, 3)
    centers = np.stack([-P[:3, :3].T @ P[:3, 3] for P in seq["poses"]])
    assert all(is_rigid(P, atol=1e-9) for P in seq["poses"])
    np.testing.assert_allclose(np.linalg.norm(np.diff(centers, axis=0), axis=1), 0.2, atol=1e-9)
    # view 0's depth seen from view 2 is view 2's depth wherever the point is not occluded
    K = torch.from_numpy(seq["K"])
    T = torch.from_numpy(seq["poses"][2] @ np.linalg.inv(seq["poses"][0]))
    depth = torch.from_numpy(seq["depths"][0])[None]
    seen, valid = warp_to_reference(torch.from_numpy(seq["depths"][2])[None], depth, K, T)
    v, u = torch.meshgrid(torch.arange(96.0), torch.arange(128.0), indexing="ij")
    points = torch.linalg.inv(K.double()) @ torch.stack([u, v, torch.ones_like(u)]).reshape(
        3, -1).double() * depth.double().reshape(1, -1)
    z = (T[:3, :3] @ points + T[:3, 3:])[2].reshape(96, 128)
    agree = valid & ((seen[0] - z).abs() < 0.01 * z)
    assert valid.float().mean() > 0.5 and agree.sum() > 0.7 * valid.sum()
    assert np.array_equal(render_sequence(3, views=3, height=96, width=128, step=0.2)["images"],
                          seq["images"])


def test_layouts_and_bad_arguments():
    for layout in LAYOUTS:
        scene = random_photo_scene(np.random.default_rng(0), layout)
        assert scene.layout == layout and len(scene.objects) >= 3
    with pytest.raises(ValueError, match="layout"):
        random_photo_scene(np.random.default_rng(0), "cave")
    with pytest.raises(ValueError, match="views"):
        render_sequence(0, views=1)
