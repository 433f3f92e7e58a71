"""How close a reconstructed point cloud is to the true surface, once both share a frame.

A cloud from structure from motion lives in SfM's frame: its scale, rotation and origin are
arbitrary. :func:`align_cameras` maps it into the true frame from the cameras that both know
(their rotations, then scale and offset by least squares on their centres). :func:`cloud_scores` then
gives, at a distance ``tau``, the precision (share of reconstructed points within ``tau`` of the
true cloud), the recall (share of true points within ``tau`` of the reconstruction) and their
harmonic mean, the F-score: the scores of the ETH3D and Tanks and Temples benchmarks.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np


def align_cameras(src_poses: np.ndarray, dst_poses: np.ndarray
                  ) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)`` with ``x_dst = s R x_src + t`` mapping the frame of one set of
    world-to-camera poses (N, 4, 4) onto another's, from the cameras' rotations and centres.

    Rotations, because camera centres along a path are close to collinear, which leaves a
    rotation about the path free. With ``P = [Q | q]``, each camera gives
    ``R = Q_dst^T Q_src``; R is the rotation nearest their sum (``U S V^T`` of its SVD, ``S``
    flipping the last axis where needed), then with the centred centres ``a`` (src) and ``b``
    (dst): ``s = Σ b·(R a) / Σ |a|^2`` and ``t = μ_dst - s R μ_src``.
    """
    src, dst = np.asarray(src_poses, np.float64), np.asarray(dst_poses, np.float64)
    if src.shape != dst.shape or src.ndim != 3 or src.shape[1:] != (4, 4) or len(src) < 2:
        raise ValueError(f"align_cameras needs two (N, 4, 4) pose arrays with N >= 2, got "
                         f"{src.shape} and {dst.shape}")
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", dst[:, :3, :3], src[:, :3, :3]))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
    src_centers, dst_centers = camera_centers(src), camera_centers(dst)
    a, b = src_centers - src_centers.mean(0), dst_centers - dst_centers.mean(0)
    if (a ** 2).sum() <= 0:
        raise ValueError("align_cameras: the source cameras share one centre (no scale)")
    s = float(np.einsum("ni,ni->", b, a @ R.T) / (a ** 2).sum())
    return s, R, dst_centers.mean(0) - s * R @ src_centers.mean(0)


def camera_centers(poses: np.ndarray) -> np.ndarray:
    """(N, 3) centres ``-Q^T q`` of world-to-camera poses ``[Q | q]`` (N, 4, 4)."""
    return -np.einsum("nji,nj->ni", poses[:, :3, :3], poses[:, :3, 3])


def cloud_scores(points: np.ndarray, truth: np.ndarray, taus: Sequence[float]) -> dict:
    """Precision, recall and F-score of ``points`` against ``truth`` (both (N, 3), one frame) at
    each distance in ``taus``, and the median distance of the points to the true cloud."""
    from scipy.spatial import cKDTree

    points, truth = np.asarray(points, np.float64), np.asarray(truth, np.float64)
    if len(truth) == 0:
        raise ValueError("cloud_scores: the true cloud is empty")
    if len(points) == 0:
        return {"points": 0, "median_distance": float("inf"),
                **{f"tau_{tau:g}": {"precision": 0.0, "recall": 0.0, "f_score": 0.0}
                   for tau in taus}}
    to_truth = cKDTree(truth).query(points)[0]
    to_points = cKDTree(points).query(truth)[0]
    scores = {"points": int(len(points)), "median_distance": float(np.median(to_truth))}
    for tau in taus:
        precision, recall = float((to_truth <= tau).mean()), float((to_points <= tau).mean())
        f_score = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        scores[f"tau_{tau:g}"] = {"precision": precision, "recall": recall, "f_score": f_score}
    return scores
