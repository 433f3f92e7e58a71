"""Test helpers for the data tests: an independent pure-torch inverse warp, image metrics and
the KITTI devkit's D1."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def warp_to_reference(src_image: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                      src_T_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample a source image at the projections of the reference pixels' 3D points.

    Args: src_image (3, H, W), depth (1, H, W) reference z-depth, K (3, 3), src_T_ref (4, 4).
    Returns: the warped image (3, H, W) and a (H, W) bool mask of pixels with valid depth that
    land inside the source image in front of its camera.
    """
    _, height, width = src_image.shape
    K = K.double()
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1)
    z = depth.double().reshape(1, -1)
    points = torch.linalg.inv(K) @ pixels * z
    src = src_T_ref.double()[:3, :3] @ points + src_T_ref.double()[:3, 3:]
    proj = K @ src
    us = proj[0] / proj[2]
    vs = proj[1] / proj[2]
    valid = (z[0] > 0) & torch.isfinite(z[0]) & (src[2] > 1e-6)
    valid &= (us >= 0) & (us <= width - 1) & (vs >= 0) & (vs <= height - 1)
    # align_corners=True: -1 and 1 are the centres of the first and last pixels (DESIGN §2).
    grid = torch.stack([us / (width - 1) * 2 - 1, vs / (height - 1) * 2 - 1], -1)
    grid = torch.where(valid[:, None], grid, torch.full_like(grid, -2.0))
    warped = F.grid_sample(src_image[None].double(), grid.reshape(1, height, width, 2),
                           mode="bilinear", padding_mode="zeros", align_corners=True)[0]
    return warped.float(), valid.reshape(height, width)


def mean_abs_error(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean absolute difference over the (H, W) mask of two (C, H, W) images."""
    return float((a - b).abs().mean(0)[mask].mean())


def angle_degrees(n1: torch.Tensor, n2: torch.Tensor) -> torch.Tensor:
    """Per-pixel angle in degrees between two (3, ...) normal maps."""
    cosine = (n1 * n2).sum(0) / (n1.norm(dim=0) * n2.norm(dim=0)).clamp(min=1e-12)
    return torch.rad2deg(torch.acos(cosine.clamp(-1, 1)))


def smooth_interior(depth: torch.Tensor, normal: torch.Tensor, window: int = 7,
                    max_angle: float = 15.0) -> torch.Tensor:
    """(H, W) mask of pixels away from edges: the whole window lies in the image, has valid depth
    within 5 % of the centre's, and ground-truth normals within ``max_angle`` of the centre's."""
    r = window // 2
    z = depth[0]
    height, width = z.shape
    mask = torch.zeros(height, width, dtype=torch.bool)
    inner = (slice(r, height - r), slice(r, width - r))
    ok = torch.ones(height - 2 * r, width - 2 * r, dtype=torch.bool)
    centre_z, centre_n = z[inner], normal[:, inner[0], inner[1]]
    cos_limit = torch.cos(torch.deg2rad(torch.tensor(max_angle)))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            zn = z[r + dy:height - r + dy, r + dx:width - r + dx]
            nn = normal[:, r + dy:height - r + dy, r + dx:width - r + dx]
            ok &= (zn > 0) & ((zn - centre_z).abs() < 0.05 * centre_z)
            ok &= (nn * centre_n).sum(0) > cos_limit
    mask[inner] = ok & (centre_z > 0)
    return mask


def devkit_d1(disparities):
    """KITTI 2015 devkit D1 over a data set: outliers (> 3 px and > 5 %) of all images over the
    valid pixels (gt > 0) of all images."""
    outliers = valid = 0
    for pred, gt in disparities:
        known = gt > 0
        error = (pred - gt).abs()
        outliers += int(((error > 3) & (error > 0.05 * gt) & known).sum())
        valid += int(known.sum())
    return 100.0 * outliers / valid
