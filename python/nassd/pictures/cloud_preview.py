"""A picture of a point cloud and its cameras, rendered with matplotlib (no 3D viewer needed).

Two panels, in the frame of the mean camera (x right, y down, z forward): the cloud as seen
from behind the cameras (a perspective view, far points drawn first so near ones cover them),
and a top view (x against z) with the camera centres marked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _mean_camera(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (rows: the mean camera's axes in world coordinates) and centre."""
    R = poses[:, :3, :3]
    u, _, vt = np.linalg.svd(R.mean(0))            # nearest rotation to the mean (chordal)
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        rotation = u @ np.diag([1, 1, -1]) @ vt
    centers = -np.einsum("nji,nj->ni", R, poses[:, :3, 3])
    return rotation, centers.mean(0)


def render_cloud_preview(path: str | Path, points: np.ndarray, colors: np.ndarray,
                         poses: np.ndarray, max_points: int = 200_000,
                         title: str = "fused point cloud", unit: str = "m") -> Path:
    """Write a PNG of (N, 3) world points with (N, 3) uint8 colours and (V, 4, 4) world-to-camera
    poses, the top view's axes in ``unit``; at most ``max_points`` points are drawn (a regular
    subsample)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    total = len(points)
    step = max(1, -(-total // max_points))
    points, colors = points[::step].astype(np.float64), colors[::step]
    rotation, center = _mean_camera(poses)
    local = (points - center) @ rotation.T                 # mean-camera coordinates
    cams = (-np.einsum("nji,nj->ni", poses[:, :3, :3], poses[:, :3, 3]) - center) @ rotation.T
    figure, (front, top) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=100)
    # marker area (points^2) so that the drawn points about cover a panel of ~400x350 pixels
    marker = float(np.clip(1.5e5 / max(len(points), 1), 0.5, 20.0))
    if len(points):
        extent = float(np.percentile(np.linalg.norm(local, axis=1), 90)) or 1.0
        eye = local + np.array([0.0, 0.15, 0.6]) * extent  # step back and up a little
        ahead = eye[:, 2] > 1e-3 * extent
        order = np.argsort(-eye[ahead, 2])
        x = eye[ahead, 0][order] / eye[ahead, 2][order]
        y = eye[ahead, 1][order] / eye[ahead, 2][order]
        front.scatter(x, y, c=colors[ahead][order] / 255.0, s=marker, marker="s", linewidths=0)
        front.set_xlim(*np.percentile(x, [1, 99]))
        front.set_ylim(*np.percentile(y, [99, 1]))                 # image y runs down
        top.scatter(local[:, 0], local[:, 2], c=colors / 255.0, s=marker, marker="s",
                    linewidths=0)
    top.scatter(cams[:, 0], cams[:, 2], c="red", s=12, marker="^", label="cameras")
    top.legend(loc="upper right", fontsize=8)
    top.set_aspect("equal", adjustable="datalim")
    front.set_title(f"{title}: {total:,} points", fontsize=10)
    top.set_title("top view (x, z of the mean camera)", fontsize=10)
    front.set_xticks([]), front.set_yticks([])
    top.set_xlabel(f"x ({unit})"), top.set_ylabel(f"z, forward ({unit})")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    plt.close(figure)
    return path
