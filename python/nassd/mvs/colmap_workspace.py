"""A COLMAP dense workspace of nassd's depth and normal maps, and COLMAP's fusion and meshing
over it (pycolmap, on the CPU).

The workspace is the layout COLMAP's ``image_undistorter`` writes and its ``patch_match_stereo``
fills, so ``colmap stereo_fusion`` / ``pycolmap.stereo_fusion(..., workspace_format="COLMAP",
input_type="geometric")`` and ``poisson_meshing`` run on it as on COLMAP's own::

    images/<name>                              the (undistorted) images of the model
    sparse/                                    the pinhole model (cameras, images, points3D)
    stereo/depth_maps/<name>.geometric.bin     z-depth in the model's units (data/colmap_dense.py)
    stereo/normal_maps/<name>.geometric.bin    camera-frame normals, towards the camera
    stereo/patch-match.cfg                     per image: its name, then its source views
    stereo/fusion.cfg                          the images to fuse, one name a line

The maps may be smaller than the images (nassd's network input): COLMAP scales each camera's
intrinsics by the map's width and height ratios, the area mapping ``data/resample.py`` uses.
COLMAP's stereo stages put pixel (row, col) of a map on the ray through (col, row) with those
intrinsics, i.e. half a map pixel from the SfM model's +0.5 pixel centres; its own PatchMatch
maps share that offset, so the maps here are written pixel for pixel, as COLMAP's would be.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from nassd.mvs.colmap import ColmapViews, _load_reconstruction, _require_pycolmap
from nassd.data.colmap_dense import depth_for_colmap, normals_for_colmap, write_array
from nassd.data.io import PathLike
from nassd.data.ply import read_ply

INPUT_TYPE = "geometric"
# pycolmap 4.2.1's Poisson meshing crashed the process (in its surface trimmer) on clouds of 1
# and 4 points, not on 6 to 100; a cloud of fewer than this holds no surface worth meshing.
MIN_MESH_POINTS = 32


def map_path(workspace: PathLike, kind: str, name: str, input_type: str = INPUT_TYPE) -> Path:
    """``workspace/stereo/<kind>_maps/<name>.<input_type>.bin`` (kind: depth or normal)."""
    if kind not in ("depth", "normal"):
        raise ValueError(f"kind must be depth or normal, got {kind!r}")
    return Path(workspace) / "stereo" / f"{kind}_maps" / f"{name}.{input_type}.bin"


def write_dense_workspace(workspace: PathLike, views: ColmapViews, model_dir: PathLike,
                          depths: torch.Tensor, normals: torch.Tensor,
                          sources: Sequence[Sequence[int]],
                          keep: Optional[torch.Tensor] = None) -> Path:
    """Write a COLMAP dense workspace (module docstring) of per-view maps.

    Args:
        workspace: the folder to write (created).
        views: the model's registered images (``data.colmap.read_colmap_model``); their images
            are copied into ``images/``.
        model_dir: the pinhole COLMAP model ``views`` was read from, copied into ``sparse/``.
        depths: (N, H, W) z-depth per view in the model's units, in ``views`` order.
        normals: (N, 3, H, W) camera-frame normals (oriented towards the camera).
        sources: per view, the indices of its source views (``patch-match.cfg``).
        keep: (N, H, W) bool, the pixels to write; the others get no depth (0).
    """
    count = len(views)
    if depths.dim() != 3 or len(depths) != count:
        raise ValueError(f"depths must be ({count}, H, W) for the model's {count} views, got "
                         f"{tuple(depths.shape)}")
    if tuple(normals.shape) != (count, 3, *depths.shape[1:]):
        raise ValueError(f"normals must be ({count}, 3, {depths.shape[1]}, {depths.shape[2]}), "
                         f"got {tuple(normals.shape)}")
    if len(sources) != count or any(not 0 <= s < count for row in sources for s in row):
        raise ValueError(f"sources must list, for each of the {count} views, indices in "
                         f"[0, {count})")
    workspace = Path(workspace)
    (workspace / "sparse").mkdir(parents=True, exist_ok=True)
    _load_reconstruction(model_dir).write_binary(workspace / "sparse")
    for name, path in zip(views.names, views.image_paths):
        target = workspace / "images" / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target)
    for i, name in enumerate(views.names):
        depth = depths[i].double().numpy()
        if keep is not None:
            depth = np.where(keep[i].numpy(), depth, 0.0)
        write_array(map_path(workspace, "depth", name), depth_for_colmap(depth))
        write_array(map_path(workspace, "normal", name),
                    normals_for_colmap(normals[i].double().numpy(), depth))
    stereo = workspace / "stereo"
    (stereo / "patch-match.cfg").write_text("".join(
        f"{name}\n{', '.join(views.names[s] for s in row)}\n"
        for name, row in zip(views.names, sources)))
    (stereo / "fusion.cfg").write_text("".join(f"{name}\n" for name in views.names))
    return workspace


def stereo_fusion(workspace: PathLike, output: PathLike, max_reprojection: float = 2.0,
                  max_relative_depth: float = 0.01, max_normal_error: float = 10.0,
                  min_pixels: int = 5, threads: Optional[int] = None) -> int:
    """COLMAP's fusion of a dense workspace's geometric maps into the PLY ``output``.

    A pixel joins a point when its depth is within ``max_relative_depth``, its reprojection
    within ``max_reprojection`` pixels and its normal within ``max_normal_error`` degrees of the
    point's first pixel; points of fewer than ``min_pixels`` pixels (over all views) are dropped.
    The defaults are COLMAP's. ``threads``: None for torch's thread count. Returns the number
    of fused points.
    """
    pycolmap = _require_pycolmap()
    options = pycolmap.StereoFusionOptions()
    options.max_reproj_error = max_reprojection
    options.max_depth_error = max_relative_depth
    options.max_normal_error = max_normal_error
    options.min_num_pixels = min_pixels
    options.num_threads = threads or torch.get_num_threads()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fused = pycolmap.stereo_fusion(output, Path(workspace), workspace_format="COLMAP",
                                   input_type=INPUT_TYPE, options=options, output_type="PLY")
    return fused.num_points3D()


def poisson_mesh(cloud: PathLike, mesh: PathLike, depth: int = 10, trim: float = 7.0,
                 threads: Optional[int] = None) -> Path:
    """COLMAP's screened Poisson surface of an oriented cloud (a PLY with normals) into the PLY
    ``mesh``.

    ``depth``: the octree depth; ``trim``: faces where the points' density is under it are cut
    away. COLMAP's defaults (13, 10) suit its clouds of full-resolution maps; a cloud of maps
    at the network's resolution is far thinner: on the rendered sequence of
    ``bench/reconstruct_sequence.py`` (18 k points) trim 10 cut away every face, 7 kept the
    surface, and depths 10 and 11 gave the same mesh.
    """
    pycolmap = _require_pycolmap()
    vertex = read_ply(cloud)
    if "nx" not in vertex or len(vertex["x"]) < MIN_MESH_POINTS:
        raise ValueError(f"{cloud}: Poisson meshing needs a cloud with normals of at least "
                         f"{MIN_MESH_POINTS} points, this one has {len(vertex['x'])}"
                         + ("" if "nx" in vertex else " and no normals"))
    options = pycolmap.PoissonMeshingOptions(depth=depth, trim=trim,
                                             num_threads=threads or torch.get_num_threads())
    mesh = Path(mesh)
    mesh.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.poisson_meshing(Path(cloud), mesh, options)
    if not mesh.is_file():
        raise ValueError(f"Poisson meshing of {cloud} wrote no mesh (too few points?)")
    return mesh
