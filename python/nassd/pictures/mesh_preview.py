"""A picture of a triangle mesh, rendered with matplotlib (no 3D viewer needed).

The mesh is seen as :mod:`nassd.pictures.cloud_preview` sees a cloud: from behind and above the mean
camera. Triangles are drawn far to near (the painter's algorithm), each in its vertices' mean
colour shaded by ``0.35 + 0.65 |n · v|`` (n its normal, v the unit ray to it), so the surface's
shape shows even where its colours are flat.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from nassd.pictures.cloud_preview import _mean_camera


def render_mesh_preview(path: str | Path, vertices: np.ndarray, faces: np.ndarray,
                        poses: np.ndarray, colors: Optional[np.ndarray] = None,
                        max_faces: int = 400_000, title: str = "Poisson mesh") -> Path:
    """Write a PNG of a mesh: (N, 3) world vertices, (M, 3) vertex indices, (V, 4, 4)
    world-to-camera poses (the view), optional (N, 3) uint8 vertex colours (grey without);
    at most ``max_faces`` triangles are drawn (a regular subsample)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    path = Path(path)
    faces = np.asarray(faces, np.int64)
    total = len(faces)
    faces = faces[::max(1, -(-total // max_faces))]
    rotation, center = _mean_camera(poses)
    local = (np.asarray(vertices, np.float64) - center) @ rotation.T
    figure, axes = plt.subplots(figsize=(6, 4.5), dpi=100)
    if len(faces):
        extent = float(np.percentile(np.linalg.norm(local, axis=1), 90)) or 1.0
        eye = local + np.array([0.0, 0.15, 0.6]) * extent
        corners = eye[faces]                                          # (M, 3, 3)
        ahead = (corners[:, :, 2] > 1e-3 * extent).all(1)
        corners, faces = corners[ahead], faces[ahead]
        order = np.argsort(-corners[:, :, 2].mean(1))
        corners, faces = corners[order], faces[order]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        ray = corners.mean(1)
        cosine = np.abs((normal * ray).sum(1)) / np.maximum(
            np.linalg.norm(normal, axis=1) * np.linalg.norm(ray, axis=1), 1e-12)
        base = (np.full((len(faces), 3), 0.8) if colors is None
                else np.asarray(colors, np.float64)[faces].mean(1) / 255.0)
        shade = np.clip(base * (0.35 + 0.65 * cosine)[:, None], 0, 1)
        projected = corners[:, :, :2] / corners[:, :, 2:]
        axes.add_collection(PolyCollection(projected, facecolors=shade, edgecolors="none",
                                           antialiaseds=False))
        flat = projected.reshape(-1, 2)
        axes.set_xlim(*np.percentile(flat[:, 0], [1, 99]))
        axes.set_ylim(*np.percentile(flat[:, 1], [99, 1]))             # image y runs down
    axes.set_title(f"{title}: {total:,} triangles", fontsize=10)
    axes.set_xticks([]), axes.set_yticks([])
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    plt.close(figure)
    return path
