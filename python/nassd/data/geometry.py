"""Camera geometry in the conventions of DESIGN.md §2 (OpenCV axes, integer pixel centres)."""

from __future__ import annotations

import numpy as np
import torch


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Homogeneous pixel coordinates (u, v, 1) of every pixel centre, shape (3, H, W)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)])


def valid_depth(depth: torch.Tensor) -> torch.Tensor:
    """Ground-truth mask: depth is finite and positive (0, NaN and inf mean "no value")."""
    return torch.isfinite(depth) & (depth > 0)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points X = Z K^-1 (u, v, 1) of a depth map.

    Args:
        depth: (B, 1, H, W) z-depth.
        K: (B, 3, 3) intrinsics at the depth map's resolution.
    Returns:
        (B, 3, H, W) points; pixels with invalid depth give non-finite or zero points.
    """
    batch, _, height, width = depth.shape
    rays = torch.linalg.solve(K, pixel_grid(height, width, K.dtype, K.device).reshape(1, 3, -1))
    return rays.reshape(batch, 3, height, width) * depth


def to_homogeneous_pose(P: np.ndarray) -> np.ndarray:
    """(..., 3, 4) [R|t] -> (..., 4, 4) with last row (0, 0, 0, 1)."""
    bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), P.shape[:-2] + (1, 4))
    return np.concatenate([P, bottom], axis=-2)


def relative_pose(P_src: np.ndarray, P_ref: np.ndarray) -> np.ndarray:
    """``src_T_ref = P_src P_ref^-1`` from two (4, 4) world-to-camera poses."""
    return P_src @ np.linalg.inv(P_ref)


def is_rigid(T: np.ndarray, atol: float = 1e-3) -> bool:
    """True when a finite (4, 4) pose has an orthonormal rotation with determinant +1."""
    if not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1) < atol)
