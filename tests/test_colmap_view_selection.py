"""MVSNet's view selection on sparse models: co-visible points weighted by triangulation angle."""
import numpy as np
import pytest
import torch

from nassd.data.synthetic.cameras import look_at
from nassd.data.view_selection import (baseline_angle_weight, covisibility_scores,
                                       select_covisible_views)


def brute_force_scores(points, centers, visibility):
    """The MVSNet formula written out per pair and point, in world coordinates."""
    n = len(centers)
    scores = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            for p in set(visibility[i].tolist()) & set(visibility[j].tolist()):
                a, b = centers[i] - points[p], centers[j] - points[p]
                theta = np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b),
                                                     -1, 1)))
                scores[i, j] += float(baseline_angle_weight(torch.tensor(theta)))
    return scores


def test_scores_match_the_formula_on_a_random_model(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    centers = rng.uniform(-1.5, 1.5, (5, 3)) * [1, 0.2, 1]
    poses = np.stack([look_at(c, np.array([0, 6.0, 0])) for c in centers])
    points = rng.uniform(-2, 2, (150, 3)) + [0, 6, 0]
    visibility = [np.sort(rng.choice(150, rng.integers(20, 120), replace=False)) for _ in range(5)]
    scores = covisibility_scores(torch.from_numpy(points), torch.from_numpy(poses),
                                 [torch.from_numpy(v) for v in visibility])
    np.testing.assert_allclose(scores.numpy(), brute_force_scores(points, centers, visibility),
                               rtol=1e-9, atol=1e-12)


def test_selection_prefers_shared_points_at_a_useful_baseline():
    # view 0 and 1: 5 degrees apart on 40 shared points; view 2: almost the same centre as 0
    # (no parallax); view 3 sees none of view 0's points.
    target = np.array([0, 5.0, 0])
    centers = np.array([[0, 0, 0], [5 * np.tan(np.radians(5)), 0, 0], [0.001, 0, 0], [0, 1, 0]])
    poses = torch.from_numpy(np.stack([look_at(c, target) for c in centers]))
    points = torch.from_numpy(np.random.default_rng(0).normal(0, 0.05, (60, 3)) + target)
    shared = torch.arange(40)
    visibility = [shared, shared, shared, torch.arange(40, 60)]
    scores = covisibility_scores(points, poses, visibility)
    assert scores[0, 3] == 0 and scores[0, 1] > 30 and scores[0, 2] < 1e-3
    torch.testing.assert_close(scores, scores.T)
    chosen = select_covisible_views(scores, 2)
    assert chosen.shape == (4, 2) and chosen[0].tolist() == [1, 2]
    assert (chosen != torch.arange(4)[:, None]).all()
    with pytest.raises(ValueError, match="at most 3"):
        select_covisible_views(scores, 4)
    with pytest.raises(ValueError, match="visibility has 3 entries for 4 poses"):
        covisibility_scores(points, poses, visibility[:3])
