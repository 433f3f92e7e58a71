"""Fusion of per-view depth maps into one point cloud by geometric consistency (as MVSNet's).

A pixel p of view r with depth d is checked against each of its source views s: its 3D point
projects into s at p_s; s's depth there (bilinear in inverse depth) gives a point of s, which projects back into
r at p' with depth d'. The views agree on p when

    |p' - p| < max_reprojection (pixels)   and   |d' - d| / d < max_relative_depth.

A pixel is kept when at least ``min_views`` sources agree; its point is the mean of its own 3D
point and the agreeing sources' points (in world coordinates), its colour the reference image's,
its normal the reference normal map's, rotated into the world. A depth map that disagrees with
the others (a wrong scale, a failed view) finds no agreeing sources and drops out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from nassd.data.geometry import backproject, valid_depth


@dataclass
class FusedCloud:
    """Points (N, 3) float32 in world coordinates, colours (N, 3) uint8, normals (N, 3) float32
    or None, and per view the (H, W) bool mask of the pixels it contributed."""

    points: np.ndarray
    colors: np.ndarray
    normals: Optional[np.ndarray]
    kept: list[np.ndarray]


def _project(points: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(3, N) camera points -> (2, N) pixels and (N,) z."""
    z = points[2]
    pixels = (K @ points)[:2] / torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    return pixels, z


def _sample(depth: torch.Tensor, pixels: torch.Tensor,
            max_spread: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths of an (H, W) map at (2, N) pixels, and whether each sample is trustworthy: its
    four neighbours are valid (not across a hole or the image border) and within a factor
    ``1 + max_spread`` of each other (not across a depth edge, where a blend of the near and
    the far surface lies on neither).

    Inverse depth is interpolated bilinearly: on a plane it is affine in the pixel coordinates,
    so the sample is exact there (depth itself is not, and would bend planes between pixels).
    """
    height, width = depth.shape
    valid = valid_depth(depth)
    inverse = torch.where(valid, 1.0 / torch.where(valid, depth, 1.0), 0.0)
    grid = torch.stack([pixels[0] / max(width - 1, 1) * 2 - 1,
                        pixels[1] / max(height - 1, 1) * 2 - 1], -1).reshape(1, 1, -1, 2)
    stacked = torch.stack([inverse, valid.to(depth.dtype)])[None]
    sampled = F.grid_sample(stacked, grid.to(depth.dtype), mode="bilinear",
                            padding_mode="zeros", align_corners=True)[0, :, 0]
    # spread of each 2x2 cell, indexed by its top-left pixel
    cells = inverse[None, None]
    spread = F.max_pool2d(cells, 2, 1) / (-F.max_pool2d(-cells, 2, 1)).clamp(min=1e-300) - 1
    col = pixels[0].floor().clamp(0, max(width - 2, 0)).long()
    row = pixels[1].floor().clamp(0, max(height - 2, 0)).long()
    ok = (sampled[1] > 1 - 1e-6) & (spread[0, 0, row, col] < max_spread)
    return torch.where(ok, 1.0 / torch.where(ok, sampled[0], 1.0), 0.0), ok


def check_consistency(depth_ref: torch.Tensor, K_ref: torch.Tensor, depth_src: torch.Tensor,
                      K_src: torch.Tensor, src_T_ref: torch.Tensor,
                      max_reprojection: float = 1.0, max_relative_depth: float = 0.01
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Which reference pixels a source depth map agrees with (module docstring).

    Args:
        depth_ref: (H, W) reference z-depth (invalid: 0, NaN, inf). K_ref: (3, 3).
        depth_src: (Hs, Ws) source z-depth. K_src: (3, 3). src_T_ref: (4, 4).
    Returns:
        (H, W) bool agreement and the (3, H, W) source points in reference-camera coordinates.
    """
    height, width = depth_ref.shape
    dtype = torch.float64
    depth_ref, depth_src = depth_ref.to(dtype), depth_src.to(dtype)
    K_ref, K_src, src_T_ref = K_ref.to(dtype), K_src.to(dtype), src_T_ref.to(dtype)
    valid = valid_depth(depth_ref)
    ref_points = backproject(torch.where(valid, depth_ref, 0.0)[None, None], K_ref[None])[0]
    ref_points = ref_points.reshape(3, -1)
    in_src = src_T_ref[:3, :3] @ ref_points + src_T_ref[:3, 3:]
    pixels_src, z_src = _project(in_src, K_src)
    # A blend across a crease of a cell whose corners differ by s is off by up to about s/4:
    # cells up to twice the depth tolerance keep blends within half of it.
    sampled, sampled_ok = _sample(depth_src, pixels_src, 2 * max_relative_depth)
    src_points = torch.linalg.solve(
        K_src, torch.cat([pixels_src, torch.ones_like(pixels_src[:1])])) * sampled
    ref_T_src = torch.linalg.inv(src_T_ref)
    back = ref_T_src[:3, :3] @ src_points + ref_T_src[:3, 3:]
    pixels_back, depth_back = _project(back, K_ref)
    grid = torch.stack(torch.meshgrid(torch.arange(height, dtype=dtype),
                                      torch.arange(width, dtype=dtype), indexing="ij")[::-1])
    reprojection = (pixels_back - grid.reshape(2, -1)).norm(dim=0)
    flat_depth = torch.where(valid, depth_ref, 1.0).reshape(-1)
    relative = (depth_back - flat_depth).abs() / flat_depth
    agree = (valid.reshape(-1) & (z_src > 0) & sampled_ok & (depth_back > 0)
             & (reprojection < max_reprojection) & (relative < max_relative_depth))
    return agree.reshape(height, width), back.reshape(3, height, width)


def fuse_depth_maps(depths: torch.Tensor, K: torch.Tensor, poses: torch.Tensor,
                    images: torch.Tensor, sources: Sequence[Sequence[int]],
                    normals: Optional[torch.Tensor] = None,
                    confidence: Optional[torch.Tensor] = None, min_views: int = 2,
                    max_reprojection: float = 1.0, max_relative_depth: float = 0.01,
                    min_confidence: float = 0.0) -> FusedCloud:
    """One point cloud from N depth maps that agree with each other (module docstring).

    Args:
        depths: (N, H, W) z-depth per view (invalid: 0, NaN, inf).
        K: (N, 3, 3) intrinsics at the depth maps' resolution.
        poses: (N, 4, 4) world-to-camera poses.
        images: (N, 3, H, W) colours in [0, 1].
        sources: per view, the indices of the views it is checked against.
        normals: (N, 3, H, W) camera-frame normals, or None.
        confidence: (N, H, W) per-pixel confidence; pixels under ``min_confidence`` are dropped.
        min_views: sources that must agree for a pixel to be kept.
        max_reprojection, max_relative_depth: the agreement thresholds.
    """
    count, height, width = depths.shape
    if len(sources) != count or K.shape != (count, 3, 3) or poses.shape != (count, 4, 4):
        raise ValueError(f"fuse_depth_maps: {count} depth maps need {count} sources lists, "
                         f"K ({count}, 3, 3) and poses ({count}, 4, 4); got {len(sources)}, "
                         f"{tuple(K.shape)} and {tuple(poses.shape)}")
    if tuple(images.shape) != (count, 3, height, width):
        raise ValueError(f"images must be ({count}, 3, {height}, {width}), got "
                         f"{tuple(images.shape)}")
    if min_views < 1:
        raise ValueError(f"min_views must be >= 1, got {min_views}")
    poses = poses.double()
    points, colors, normal_list, kept = [], [], [], []
    for r in range(count):
        agree_count = torch.zeros(height, width, dtype=torch.int64)
        total = backproject(torch.where(valid_depth(depths[r]), depths[r], 0.0)[None, None]
                            .double(), K[r].double()[None])[0]
        for s in sources[r]:
            agree, back = check_consistency(depths[r], K[r], depths[s], K[s],
                                            poses[s] @ torch.linalg.inv(poses[r]),
                                            max_reprojection, max_relative_depth)
            agree_count += agree
            total += torch.where(agree, back, 0.0)
        keep = agree_count >= min_views
        if confidence is not None:
            keep &= confidence[r] >= min_confidence
        mean = (total / (agree_count + 1))[:, keep]               # (3, n) reference frame
        world_T_ref = torch.linalg.inv(poses[r])
        points.append((world_T_ref[:3, :3] @ mean + world_T_ref[:3, 3:]).T.float().numpy())
        rgb = (images[r].clamp(0, 1) * 255 + 0.5).to(torch.uint8)
        colors.append(rgb[:, keep].T.numpy())
        if normals is not None:
            n = world_T_ref[:3, :3] @ normals[r].double()[:, keep]
            normal_list.append((n / n.norm(dim=0).clamp(min=1e-12)).T.float().numpy())
        kept.append(keep.numpy())
    return FusedCloud(np.concatenate(points), np.concatenate(colors),
                      np.concatenate(normal_list) if normals is not None else None, kept)
