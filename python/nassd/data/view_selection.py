"""Source-view selection by the baseline-angle score of the NAS paper (after MVSNet).

The score of a source view for a reference view sums, over scene points p seen by both, a
piecewise Gaussian of the baseline angle theta(p) between the rays from the two camera centres
to p:

    G(theta) = exp(-(theta - theta0)^2 / (2 sigma1^2))   for theta <= theta0
               exp(-(theta - theta0)^2 / (2 sigma2^2))   for theta >  theta0

with theta0 = 5 degrees, sigma1 = 1, sigma2 = 10: tiny baselines (no depth signal) are punished
hard, wide ones (occlusion, appearance change) gently.
"""

from __future__ import annotations

import math

import torch

from nassd.data.geometry import backproject, valid_depth


def baseline_angle_weight(theta: torch.Tensor, theta0: float = 5.0, sigma1: float = 1.0,
                          sigma2: float = 10.0) -> torch.Tensor:
    """The piecewise Gaussian G(theta) above, for angles in degrees (any shape)."""
    sigma = torch.where(theta <= theta0, torch.full_like(theta, sigma1), torch.full_like(theta, sigma2))
    return torch.exp(-((theta - theta0) ** 2) / (2 * sigma ** 2))


def baseline_angles(points: torch.Tensor, src_T_ref: torch.Tensor) -> torch.Tensor:
    """Angle in degrees at each point between the rays to the reference and source centres.

    Args:
        points: (N, 3) points in reference-camera coordinates.
        src_T_ref: (4, 4) pose; the source centre in reference coordinates is ``-R^T t``.
    Returns:
        (N,) angles in [0, 180].
    """
    R, t = src_T_ref[:3, :3], src_T_ref[:3, 3]
    src_center = -R.T @ t
    to_ref = -points
    to_src = src_center - points
    cosine = (to_ref * to_src).sum(-1) / (to_ref.norm(dim=-1) * to_src.norm(dim=-1)).clamp(min=1e-12)
    return torch.rad2deg(torch.acos(cosine.clamp(-1.0, 1.0)))


def view_score(points: torch.Tensor, src_T_ref: torch.Tensor, K: torch.Tensor | None = None,
               image_size: tuple[int, int] | None = None, **weight_args) -> torch.Tensor:
    """Sum of G(theta) over the points the source view sees.

    Args:
        points: (N, 3) scene points in reference-camera coordinates (e.g. from
            :func:`points_from_depth`).
        src_T_ref: (4, 4) reference-to-source pose.
        K, image_size: the source intrinsics (3, 3) and (height, width); when given, points that
            project outside the source image do not count. Points behind the source never count.
        weight_args: ``theta0``, ``sigma1``, ``sigma2`` of :func:`baseline_angle_weight`.
    Returns:
        A scalar tensor.
    """
    src_points = points @ src_T_ref[:3, :3].T + src_T_ref[:3, 3]
    seen = src_points[:, 2] > 0
    if K is not None and image_size is not None:
        height, width = image_size
        pixels = src_points @ K.T
        u = pixels[:, 0] / pixels[:, 2].clamp(min=1e-12)
        v = pixels[:, 1] / pixels[:, 2].clamp(min=1e-12)
        seen &= (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    weights = baseline_angle_weight(baseline_angles(points, src_T_ref), **weight_args)
    return (weights * seen).sum()


def select_source_views(points: torch.Tensor, src_T_refs: torch.Tensor, num_views: int,
                        K: torch.Tensor | None = None, image_size: tuple[int, int] | None = None,
                        **weight_args) -> torch.Tensor:
    """Indices of the ``num_views`` candidates with the highest :func:`view_score`, best first.

    Args:
        points: (N, 3) scene points in reference-camera coordinates.
        src_T_refs: (M, 4, 4) candidate poses, M >= num_views.
        K, image_size, weight_args: as in :func:`view_score`.
    Returns:
        (num_views,) int64 indices into the candidates; equal scores keep candidate order.
    """
    if src_T_refs.dim() != 3 or src_T_refs.shape[1:] != (4, 4):
        raise ValueError(f"src_T_refs must be (M, 4, 4), got {tuple(src_T_refs.shape)}")
    if not 0 < num_views <= src_T_refs.shape[0]:
        raise ValueError(f"cannot choose {num_views} views from {src_T_refs.shape[0]} candidates")
    scores = torch.stack([view_score(points, T, K, image_size, **weight_args) for T in src_T_refs])
    return torch.sort(scores, descending=True, stable=True).indices[:num_views]


def points_from_depth(depth: torch.Tensor, K: torch.Tensor, max_points: int = 1024) -> torch.Tensor:
    """About ``max_points`` valid points of a depth map, on a regular pixel lattice.

    Args:
        depth: (1, H, W) z-depth. K: (3, 3).
    Returns:
        (N, 3) points in camera coordinates (N = 0 without valid depth).
    """
    height, width = depth.shape[-2:]
    step = max(1, math.ceil(math.sqrt(height * width / max_points)))
    points = backproject(depth.reshape(1, 1, height, width).double(), K.double().unsqueeze(0))[0]
    points = points[:, ::step, ::step].reshape(3, -1).T
    mask = valid_depth(depth.reshape(height, width)[::step, ::step].reshape(-1))
    return points[mask]


def covisibility_scores(points: torch.Tensor, poses: torch.Tensor,
                        visibility: list[torch.Tensor], **weight_args) -> torch.Tensor:
    """MVSNet's view-selection scores of every pair of views of a sparse (SfM) model.

    ``score(i, j)`` sums :func:`baseline_angle_weight` of the triangulation angle over the
    sparse points both views observe (MVSNet, Yao et al. 2018, §4.1): points seen together at a
    useful baseline count, points seen by only one view do not.

    Args:
        points: (M, 3) points in world coordinates.
        poses: (N, 4, 4) world-to-camera poses.
        visibility: per view, an int64 tensor of the indices into ``points`` it observes.
        weight_args: ``theta0``, ``sigma1``, ``sigma2`` of :func:`baseline_angle_weight`.
    Returns:
        (N, N) symmetric scores, 0 on the diagonal.
    """
    count = poses.shape[0]
    if len(visibility) != count:
        raise ValueError(f"visibility has {len(visibility)} entries for {count} poses")
    points, poses = points.double(), poses.double()
    seen = torch.zeros(count, points.shape[0], dtype=torch.bool)
    for i, indices in enumerate(visibility):
        seen[i, indices] = True
    scores = torch.zeros(count, count, dtype=torch.float64)
    for i in range(count):
        for j in range(i + 1, count):
            common = points[seen[i] & seen[j]]
            in_i = common @ poses[i, :3, :3].T + poses[i, :3, 3]
            angles = baseline_angles(in_i, poses[j] @ torch.linalg.inv(poses[i]))
            scores[i, j] = scores[j, i] = baseline_angle_weight(angles, **weight_args).sum()
    return scores


def select_covisible_views(scores: torch.Tensor, num_views: int) -> torch.Tensor:
    """(N, num_views) per view the indices of the best-scoring other views, best first.

    Args:
        scores: (N, N) pair scores, e.g. :func:`covisibility_scores`; equal scores keep index
            order.
    """
    count = scores.shape[0]
    if not 0 < num_views < count:
        raise ValueError(f"cannot choose {num_views} source views for each of {count} views "
                         f"(at most {count - 1})")
    ranked = scores.clone().fill_diagonal_(-float("inf"))
    return torch.sort(ranked, dim=1, descending=True, stable=True).indices[:, :num_views]
