"""Ground-truth surface normals from a depth map by local least-squares plane fits."""

from __future__ import annotations

import torch

from nassd.data.geometry import backproject, valid_depth


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor, window: int = 7,
                       rel_threshold: float = 0.1, min_points: int = 10) -> torch.Tensor:
    """Normals of the plane fitted to each pixel's neighbourhood of back-projected points.

    For every pixel with valid depth Z_c, the neighbours X_n in a ``window`` x ``window`` window
    with valid depth and ``|Z_n - Z_c| < rel_threshold * Z_c`` (so the fit does not straddle a
    depth edge) are fitted with a plane in the total-least-squares sense: the normal is the
    eigenvector of the smallest eigenvalue of their covariance. The defaults are the NAS authors'
    (7x7 window, 0.1 relative threshold, at least 10 points).

    Args:
        depth: (B, 1, H, W) or (1, H, W) z-depth; 0, NaN and inf are invalid.
        K: (B, 3, 3) or (3, 3) intrinsics at the depth map's resolution.
        window: odd window size in pixels.
        rel_threshold: relative depth difference above which a neighbour is not used.
        min_points: fewest points (centre included) for a fit.
    Returns:
        Unit normals in camera coordinates, oriented towards the camera (n · X < 0), shape
        (B, 3, H, W) or (3, H, W) like ``depth``; zero where depth is invalid, too few points
        pass, or the points are degenerate (collinear).

    Example:
        >>> depth = torch.full((1, 480, 640), 2.0)
        >>> K = torch.tensor([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
        >>> normals_from_depth(depth, K)[2, 240, 320]   # a fronto-parallel wall faces the camera
        tensor(-1.)
    """
    unbatched = depth.dim() == 3
    if unbatched:
        depth = depth.unsqueeze(0)
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B, 1, H, W) or (1, H, W), got {tuple(depth.shape)}")
    if K.dim() == 2:
        K = K.unsqueeze(0).expand(depth.shape[0], 3, 3)
    if K.shape != (depth.shape[0], 3, 3):
        raise ValueError(f"K must be (3, 3) or ({depth.shape[0]}, 3, 3), got {tuple(K.shape)}")
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd size >= 3, got {window}")

    dtype = depth.dtype if depth.dtype == torch.float64 else torch.float32
    depth = depth.to(dtype)
    valid = valid_depth(depth)
    depth = torch.where(valid, depth, torch.zeros_like(depth))
    points = backproject(depth, K.to(dtype))
    normal = _fit_planes(points, depth, valid, window, rel_threshold, min_points)
    return normal[0] if unbatched else normal


def _fit_planes(points, depth, valid, window, rel_threshold, min_points):
    """Plane normals from windowed moment sums; one pass over the window offsets, no unfold."""
    height, width = depth.shape[-2:]
    r = window // 2
    pad = (r, r, r, r)
    points_pad = torch.nn.functional.pad(points, pad)
    depth_pad = torch.nn.functional.pad(depth, pad)
    valid_pad = torch.nn.functional.pad(valid, pad)

    # Moments of the neighbours relative to the centre point (small numbers: no cancellation):
    # count, sum of d, and the upper triangle (rows I, columns J) of the sum of d d^T.
    I = torch.tensor([0, 0, 0, 1, 1, 2], device=points.device)
    J = torch.tensor([0, 1, 2, 1, 2, 2], device=points.device)
    count = torch.zeros_like(depth)
    first = torch.zeros_like(points)
    second = points.new_zeros(points.shape[0], 6, height, width)
    lower, upper = depth * (1 - rel_threshold), depth * (1 + rel_threshold)
    for dy in range(window):
        for dx in range(window):
            z = depth_pad[..., dy:dy + height, dx:dx + width]
            use = valid_pad[..., dy:dy + height, dx:dx + width] & (z > lower) & (z < upper)
            use = use.to(points.dtype)
            d = (points_pad[..., dy:dy + height, dx:dx + width] - points) * use
            count += use
            first += d
            second.addcmul_(d[:, I], d[:, J])

    n = count.clamp(min=1)
    mean = first / n
    cov = second / n - mean[:, I] * mean[:, J]
    c = cov.permute(0, 2, 3, 1)
    matrix = torch.stack([c[..., 0], c[..., 1], c[..., 2],
                          c[..., 1], c[..., 3], c[..., 4],
                          c[..., 2], c[..., 4], c[..., 5]], dim=-1).reshape(*c.shape[:-1], 3, 3)
    # float64 eigen-decomposition: the plane's covariance is near-singular by construction.
    eigenvalues, eigenvectors = torch.linalg.eigh(matrix.double())
    normal = eigenvectors[..., 0].to(points.dtype).permute(0, 3, 1, 2)

    # Degenerate when the points span no plane: the middle eigenvalue vanishes next to the largest.
    spread = eigenvalues[..., 1] > 1e-6 * eigenvalues[..., 2]
    ok = valid & (count >= min_points) & spread.unsqueeze(1)
    facing = (normal * points).sum(1, keepdim=True)
    normal = torch.where(facing > 0, -normal, normal)
    return torch.where(ok, normal, torch.zeros_like(normal))
