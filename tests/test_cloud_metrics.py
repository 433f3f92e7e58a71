"""Cloud scores: camera alignment recovers a known similarity; precision/recall count right."""
import numpy as np
import pytest

from nassd.evaluation.cloud_metrics import align_cameras, camera_centers, cloud_scores


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_poses(rng, centers: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(centers), 1, 1))
    for pose, center in zip(poses, centers):
        pose[:3, :3] = random_rotation(rng)
        pose[:3, 3] = -pose[:3, :3] @ center
    return poses


@pytest.mark.parametrize("path", ["scattered", "collinear"])
def test_align_cameras_recovers_a_known_similarity(path):
    rng = np.random.default_rng()
    centers = rng.normal(size=(7, 3)) if path == "scattered" else \
        np.linspace(0, 1, 7)[:, None] * rng.normal(size=3)     # a straight camera path
    src = random_poses(rng, centers)
    s, R, t = rng.uniform(0.1, 10), random_rotation(rng), rng.normal(size=3)
    # x_dst = s R x_src + t: a camera's world-to-camera pose becomes [Q R^T | s q - Q R^T t]
    dst = src.copy()
    dst[:, :3, :3] = src[:, :3, :3] @ R.T
    dst[:, :3, 3] = s * src[:, :3, 3] - np.einsum("nij,j->ni", dst[:, :3, :3], t)
    s_fit, R_fit, t_fit = align_cameras(src, dst)
    assert s_fit == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(R_fit, R, atol=1e-9)
    np.testing.assert_allclose(t_fit, t, atol=1e-8 * max(1.0, s))
    np.testing.assert_allclose(s * camera_centers(src) @ R.T + t, camera_centers(dst), atol=1e-8)


def test_align_cameras_rejects_bad_input():
    with pytest.raises(ValueError, match="N >= 2"):
        align_cameras(np.eye(4)[None], np.eye(4)[None])
    with pytest.raises(ValueError, match="one centre"):
        align_cameras(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (3, 1, 1)))


def test_cloud_scores_count_points_within_tau():
    truth = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
    # half the points lie on the truth (at its first 50 points), half 1 above it
    points = truth[:50] + np.array([0, 0, 0.0])
    points = np.concatenate([points, truth[:50] + np.array([0, 0, 1.0])])
    scores = cloud_scores(points, truth, [0.5, 1.5])
    assert scores["points"] == 100 and scores["median_distance"] == pytest.approx(0.5)
    assert scores["tau_0.5"] == {"precision": 0.5, "recall": 0.5, "f_score": 0.5}
    # at 1.5 every point reaches the truth; of the truth's other half only the row next to the
    # covered one (1 away in the plane) is reached: 60 of 100
    assert scores["tau_1.5"]["precision"] == 1.0
    assert scores["tau_1.5"]["recall"] == pytest.approx(0.6)
    assert cloud_scores(np.zeros((0, 3)), truth, [1.0])["tau_1"]["f_score"] == 0.0
