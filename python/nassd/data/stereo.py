"""Rectified stereo pairs as samples: the left view is the reference, the right the one source."""

from __future__ import annotations

import torch

from nassd.data.sample import make_sample


def disparity_to_depth(disparity: torch.Tensor, focal: float, baseline: float) -> torch.Tensor:
    """``Z = f b / d`` where the disparity d is finite and positive, 0 ("unknown") elsewhere."""
    valid = torch.isfinite(disparity) & (disparity > 0)
    return torch.where(valid, focal * baseline / torch.where(valid, disparity, 1.0), 0.0)


def rectified_pose(baseline: float) -> torch.Tensor:
    """``src_T_ref`` (4, 4) of a right camera ``baseline`` to the right of the left one.

    The right camera's centre is at x = +b in left coordinates, so ``X_right = X_left - (b, 0, 0)``.
    """
    pose = torch.eye(4, dtype=torch.float64)
    pose[0, 3] = -baseline
    return pose


def stereo_sample(left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor,
                  K: torch.Tensor, baseline: float) -> dict:
    """A sample (S = 1) from a rectified pair.

    Args:
        left, right: (3, H, W) images. disparity: (H, W) left-view disparity in pixels.
        K: (3, 3) shared rectified intrinsics. baseline: camera distance (depth unit).
    """
    if disparity.shape != left.shape[-2:] or right.shape != left.shape:
        raise ValueError(f"pair sizes differ: left {tuple(left.shape)}, right {tuple(right.shape)}, "
                         f"disparity {tuple(disparity.shape)}")
    depth = disparity_to_depth(disparity.float(), float(K[0, 0]), baseline)
    return make_sample(left, right[None], K, rectified_pose(baseline)[None], depth[None])
