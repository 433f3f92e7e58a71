"""The COLMAP stages of ``nassd reconstruct``: its dense workspace of nassd's maps and COLMAP's
fusion of them (``--colmap-workspace``), and a Poisson mesh of the fused cloud (``--mesh``).

Outputs::

    OUT_DIR/dense/                 a COLMAP dense workspace (colmap_workspace.py)
    OUT_DIR/dense/fused.ply        COLMAP's stereo fusion of nassd's maps
    OUT_DIR/dense/preview.png      a picture of that cloud
    OUT_DIR/meshed-poisson.ply     the Poisson mesh of the fused cloud (COLMAP's with
                                   --colmap-workspace, else nassd's OUT_DIR/fused.ply)
    OUT_DIR/mesh_preview.png       a picture of the mesh
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from nassd.pictures.cloud_preview import render_cloud_preview
from nassd.mvs.colmap_workspace import poisson_mesh, stereo_fusion, write_dense_workspace
from nassd.mvs.colmap import ColmapViews
from nassd.data.normals import normals_from_depth
from nassd.pictures.mesh_preview import render_mesh_preview
from nassd.data.ply import read_mesh_ply, read_ply


def run_colmap_stages(out_dir: Path, views: ColmapViews, model_dir: Path, depths: torch.Tensor,
                      normals: Optional[torch.Tensor], K: torch.Tensor,
                      sources: Sequence[Sequence[int]], keep: torch.Tensor, workspace: bool,
                      mesh: bool, lap: Callable[[str], None]) -> dict:
    """Run the stages asked for after nassd's fusion; ``lap(stage)`` times each.

    Args:
        depths: (N, H, W) in the model's units; normals: (N, 3, H, W) camera-frame, or None
            (then fitted to the depth maps); K: (N, 3, 3) at the maps' resolution;
        keep: (N, H, W) bool, the pixels confident enough to write.
    Returns:
        ``{"colmap_fused_points": n}`` and/or ``{"mesh_vertices": n, "mesh_faces": m}``.
    """
    summary, cloud = {}, out_dir / "fused.ply"
    if workspace:
        if normals is None:
            normals = normals_from_depth(depths[:, None], K)
        dense = write_dense_workspace(out_dir / "dense", views, model_dir, depths, normals,
                                      sources, keep)
        cloud = dense / "fused.ply"
        summary["colmap_fused_points"] = stereo_fusion(dense, cloud)
        fused = read_ply(cloud)
        render_cloud_preview(dense / "preview.png",
                             np.stack([fused["x"], fused["y"], fused["z"]], 1),
                             np.stack([fused["red"], fused["green"], fused["blue"]], 1),
                             views.poses, title="COLMAP's fusion of nassd's maps")
        print(f"wrote {dense} (COLMAP workspace) and {cloud} "
              f"({summary['colmap_fused_points']:,} points)")
        lap("colmap_fusion")
    if mesh:
        path = poisson_mesh(cloud, out_dir / "meshed-poisson.ply")
        vertex, faces = read_mesh_ply(path)
        if len(faces) == 0:
            raise ValueError(f"Poisson meshing of {cloud} left no surface: the cloud is too "
                             "sparse or too noisy for one")
        colors = (np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1)
                  if "red" in vertex else None)
        render_mesh_preview(out_dir / "mesh_preview.png",
                            np.stack([vertex["x"], vertex["y"], vertex["z"]], 1), faces,
                            views.poses, colors)
        summary.update(mesh_vertices=len(vertex["x"]), mesh_faces=len(faces))
        print(f"wrote {path} ({len(faces):,} triangles, from {cloud}) and "
              f"{out_dir / 'mesh_preview.png'}")
        lap("mesh")
    return summary
