"""Reconstruction: from a folder of photos to depth maps, normal maps and one point cloud.

Stages (each timed, the times printed and written to ``timings.json``):

1. ``sfm``: cameras and poses — an existing COLMAP model (``--colmap``) or pycolmap SfM on the
   CPU into ``OUT_DIR/sparse/`` (one camera per image size; files that are no readable image
   are named and left out); distorted cameras are undistorted into ``OUT_DIR/undistorted/``.
2. ``setup``: per view, source views by MVSNet's co-visibility score, the plane range from the
   view's sparse points, images resized for the network (mvs/colmap.py).
3. ``depth``: depth, normals and confidence of every view from the checkpoint, batched.
4. ``fusion``: pixels that agree with ``--min-views`` sources, fused into one cloud (mvs/fusion.py).
5. ``colmap_fusion`` (``colmap_workspace=True``): the maps as a COLMAP dense workspace in
   ``OUT_DIR/dense/``, fused by COLMAP's stereo fusion; ``mesh`` (``mesh=True``): a Poisson mesh
   of the fused cloud (mvs/colmap_route.py).

Outputs::

    OUT_DIR/views/<image>/    depth.npy/png, normal.npy/png, confidence.npy/png, points.ply
                              (as nassd infer; depths in the SfM model's units, metres only for
                              a model declared metric; every depth picture on one colour scale)
    OUT_DIR/fused.ply         the fused cloud in the model's world frame, colours and normals
    OUT_DIR/preview.png       a picture of the cloud and the cameras
    OUT_DIR/dense/, OUT_DIR/meshed-poisson.ply, OUT_DIR/mesh_preview.png   (mvs/colmap_route.py)
    OUT_DIR/dense/, OUT_DIR/meshed-poisson.ply, OUT_DIR/mesh_preview.png   (colmap_route.py)
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Optional

import torch
from tqdm import tqdm

from nassd.data.paths import path_under
from nassd.data.ply import write_ply
from nassd.data.view_selection import covisibility_scores, select_covisible_views
from nassd.models.inference import run_model, to_device
from nassd.mvs import colmap
from nassd.mvs.colmap_route import run_colmap_stages
from nassd.mvs.fusion import fuse_depth_maps
from nassd.mvs.view_outputs import view_folder_names, write_outputs
from nassd.pictures.cloud_preview import render_cloud_preview


def predict_views(model, samples: list[dict], device: torch.device, amp: str, batch_size: int,
                  on_view, progress: bool = True) -> None:
    """Run the model on every sample, ``batch_size`` at a time, calling ``on_view(i, output)``
    with each view's output as a batch of one (on the CPU)."""

    with tqdm(total=len(samples), desc="depth", unit="view", disable=not progress) as bar:
        for first in range(0, len(samples), batch_size):
            chunk = samples[first:first + batch_size]
            batch = to_device(torch.utils.data.default_collate(chunk), device)
            output = run_model(model, batch, amp, return_probability=True)
            for j in range(len(chunk)):
                on_view(first + j, dataclasses.replace(output, **{
                    f.name: getattr(output, f.name)[j:j + 1].float().cpu()
                    for f in dataclasses.fields(output) if getattr(output, f.name) is not None}))
            bar.update(len(chunk))


def _scaled(output, scale: float):
    """An output with its depths divided by ``scale`` (network units back to SfM units)."""
    return dataclasses.replace(output, **{
        name: getattr(output, name) / scale for name in ("depth_init", "depth", "refined_depth")
        if getattr(output, name) is not None})


def check_images(images: Path) -> list[str]:
    """The readable photos of ``images``, each unreadable file named in a warning line; at least
    two, else a clear error."""
    sizes, unreadable = colmap.read_image_sizes(images)
    for name, why in unreadable.items():
        print(f"warning: {images / name} is not a readable image ({why}); left out",
              file=sys.stderr)
    if len(sizes) < 2:
        raise ValueError(f"{images}: {len(sizes)} readable image(s); reconstruct needs at least "
                         "2 overlapping photos (JPEG or PNG), 10 or more for a complete cloud")
    return sorted(sizes)


def reconstruct(images: Path, out_dir: Path, net, config, device: torch.device, *,
                colmap_model: Optional[Path] = None, matcher: str = "auto",
                camera_model: str = "SIMPLE_RADIAL", num_sources: int = 4,
                size: Optional[tuple[int, int]] = None, max_size: int = 640,
                batch_size: int = 1, min_views: int = 2, max_reprojection: float = 1.0,
                max_relative_depth: float = 0.01, min_confidence: float = 0.0,
                amp: str = "none", seed: int = 0, colmap_workspace: bool = False,
                mesh: bool = False, metric: bool = False, verbose: bool = False,
                progress: bool = True) -> dict:
    """Photos in ``images`` -> the outputs listed in the module docstring, under ``out_dir``.

    ``net`` is a model on ``device`` and ``config`` its :class:`~nassd.training.TrainConfig`
    (its plane range); ``colmap_model`` an existing COLMAP model folder instead of running SfM,
    ``metric`` that model's poses are in metres (SfM's scale is arbitrary: its units are
    "SfM units"). ``verbose`` shows pycolmap's log. Views of several sizes are resized to the
    network size of the largest, each ``K`` following. ``colmap_workspace`` and ``mesh`` add
    the stages 5 of the module docstring. Returns what ``timings.json`` holds: image counts,
    network size, depth unit, seconds per stage.
    """
    if num_sources < 1 or batch_size < 1 or min_views < 1:
        raise ValueError("--num-sources, --batch-size and --min-views must be >= 1")
    if metric and colmap_model is None:
        raise ValueError("--metric declares the --colmap model's poses metric; SfM's poses "
                         "have an arbitrary scale (pass --colmap MODEL_DIR or drop --metric)")
    unit = "m" if metric else "SfM units"
    names = check_images(images)
    timings, start = {}, time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal start
        timings[stage] = round(time.perf_counter() - start, 2)
        print(f"{stage}: {timings[stage]:.1f} s")
        start = time.perf_counter()

    model_dir = colmap_model or colmap.run_sfm(images, out_dir, camera_model, matcher, seed=seed,
                                               verbose=verbose, progress=progress)
    image_dir = images
    if not colmap.is_pinhole_model(model_dir):
        model_dir, image_dir = colmap.undistort_model(model_dir, image_dir,
                                                      out_dir / "undistorted", verbose)
    views = colmap.read_colmap_model(model_dir, image_dir)
    # Checked before any view is written: "...png" is a name inside image_dir, but its folder
    # "views/.." is not inside views/.
    view_dirs = [path_under(out_dir / "views", folder, f"{model_dir}: image {name!r}")
                 for name, folder in zip(views.names, view_folder_names(list(views.names)))]
    print(f"{len(views)} of {len(names)} images registered, {len(views.points)} sparse points")
    lap("sfm")

    num_sources = min(num_sources, len(views) - 1)
    scores = covisibility_scores(torch.from_numpy(views.points), torch.from_numpy(views.poses),
                                 [torch.from_numpy(v) for v in views.visibility])
    sources = select_covisible_views(scores, num_sources).tolist()
    height, width = max(views.sizes.tolist(), key=lambda hw: hw[0] * hw[1])
    size = size or colmap.fit_size(int(height), int(width), max_size)
    vrange = colmap.scene_depth_range(views)            # one colour scale for every view
    pixels, K = colmap.load_views(views, size)
    prepared = [colmap.view_sample(views, pixels, K, i, sources[i], config.model.mindepth)
                for i in range(len(views))]
    lap("setup")

    depths = torch.zeros(len(views), *size)
    normals = torch.zeros(len(views), 3, *size) if config.model.with_nnet else None
    confidence = torch.zeros(len(views), *size)

    def on_view(i: int, output) -> None:
        sample, scale = prepared[i]
        output = _scaled(output, scale)
        write_outputs(view_dirs[i], sample, output,
                      config.model.num_planes * config.model.mindepth / scale, vrange=vrange,
                      unit=unit)
        depths[i] = output.final_depth[0, 0]
        if normals is not None:
            normals[i] = output.final_normal[0]
        confidence[i] = output.probability[0].amax(0)

    predict_views(net, [s for s, _ in prepared], device, amp, batch_size, on_view, progress)
    lap("depth")

    min_views = min(min_views, num_sources)
    cloud = fuse_depth_maps(depths, K, torch.from_numpy(views.poses), pixels, sources,
                            normals, confidence, min_views, max_reprojection,
                            max_relative_depth, min_confidence)
    write_ply(out_dir / "fused.ply", cloud.points, cloud.colors, cloud.normals)
    render_cloud_preview(out_dir / "preview.png", cloud.points, cloud.colors, views.poses,
                         unit=unit)
    lap("fusion")
    summary = {"images": len(names), "registered": len(views), "size": list(size),
               "depth_unit": unit, "seconds": timings}
    if colmap_workspace or mesh:
        summary.update(run_colmap_stages(out_dir, views, model_dir, depths, normals, K, sources,
                                         confidence >= min_confidence, colmap_workspace, mesh,
                                         lap))
    (out_dir / "timings.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {out_dir / 'fused.ply'} ({len(cloud.points):,} points, agreeing with "
          f">= {min_views} of {num_sources} sources) and {out_dir / 'preview.png'}")
    return summary
