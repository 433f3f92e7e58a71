"""``nassd reconstruct``: from a folder of photos to depth maps, normal maps and one point cloud.

Stages (each timed, the times printed and written to ``timings.json``):

1. ``sfm``: cameras and poses — an existing COLMAP model (``--colmap``) or pycolmap SfM on the
   CPU into ``OUT_DIR/sparse/``; distorted cameras are undistorted into ``OUT_DIR/undistorted/``.
2. ``setup``: per view, source views by MVSNet's co-visibility score, the plane range from the
   view's sparse points, images resized for the network (data/colmap.py).
3. ``depth``: depth, normals and confidence of every view from the checkpoint, batched.
4. ``fusion``: pixels that agree with ``--min-views`` sources, fused into one cloud (fusion.py).
5. ``colmap_fusion`` (``--colmap-workspace``): the maps as a COLMAP dense workspace in
   ``OUT_DIR/dense/``, fused by COLMAP's stereo fusion; ``mesh`` (``--mesh``): a Poisson mesh of
   the fused cloud (colmap_route.py).

Outputs::

    OUT_DIR/views/<image>/    depth.npy/png, normal.npy/png, confidence.npy/png, points.ply
                              (as nassd infer; depths in the SfM model's units)
    OUT_DIR/fused.ply         the fused cloud in the model's world frame, colours and normals
    OUT_DIR/preview.png       a picture of the cloud and the cameras
    OUT_DIR/dense/, OUT_DIR/meshed-poisson.ply, OUT_DIR/mesh_preview.png   (colmap_route.py)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Optional

import torch
from tqdm import tqdm

from .config import parse_size
from .run_options import add_run_options
from .shipped import checkpoint_or_shipped

def predict_views(model, samples: list[dict], device: torch.device, amp: str, batch_size: int,
                  on_view, progress: bool = True) -> None:
    """Run the model on every sample, ``batch_size`` at a time, calling ``on_view(i, output)``
    with each view's output as a batch of one (on the CPU)."""
    from .evaluate import run_model, to_device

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


def add_reconstruct_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "reconstruct", help="photos -> SfM -> depth and normal maps -> one fused point cloud",
        description="Structure from motion (pycolmap) or an existing COLMAP model, then depth "
                    "and normals of every view from a checkpoint, then geometric-consistency "
                    "fusion into OUT_DIR/fused.ply with a picture, OUT_DIR/preview.png.")
    parser.add_argument("images", type=Path, help="folder of photos (JPEG or PNG)")
    parser.add_argument("out_dir", type=Path, help="output folder")
    parser.add_argument("--checkpoint", type=Path,
                        help="a trained nassd checkpoint (default: the shipped model)")
    parser.add_argument("--colmap", type=Path, metavar="MODEL_DIR",
                        help="use this COLMAP model (text or binary) instead of running SfM")
    parser.add_argument("--matcher", choices=("auto", "exhaustive", "sequential"),
                        default="auto", help="SfM matching (auto: exhaustive up to 50 images)")
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL",
                        help="COLMAP camera model SfM estimates (default SIMPLE_RADIAL)")
    parser.add_argument("--num-sources", type=int, default=4,
                        help="source views per view (at most the image count - 1)")
    parser.add_argument("--max-size", type=int, default=640,
                        help="longest side of the network input (default 640)")
    parser.add_argument("--size", type=parse_size, help="network input HxW (overrides --max-size)")
    parser.add_argument("--batch-size", type=int, default=1, help="views per forward pass")
    parser.add_argument("--min-views", type=int, default=2,
                        help="sources that must agree for a pixel to be fused (default 2)")
    parser.add_argument("--max-reprojection", type=float, default=1.0,
                        help="agreement: reprojection error below this, in pixels (default 1)")
    parser.add_argument("--max-relative-depth", type=float, default=0.01,
                        help="agreement: relative depth difference below this (default 0.01)")
    parser.add_argument("--min-confidence", type=float, default=0.0,
                        help="fuse only pixels of at least this confidence")
    parser.add_argument("--colmap-workspace", action="store_true",
                        help="also write the maps as a COLMAP dense workspace, OUT_DIR/dense/, "
                             "and fuse them with COLMAP's stereo fusion (dense/fused.ply)")
    parser.add_argument("--mesh", action="store_true",
                        help="Poisson mesh of the fused cloud (COLMAP's with --colmap-workspace) "
                             "into OUT_DIR/meshed-poisson.ply, with mesh_preview.png")
    add_run_options(parser)
    parser.add_argument("--seed", type=int, default=0, help="SfM's random seed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run_reconstruct)
    return parser


def run_reconstruct(args: argparse.Namespace) -> int:
    from .checkpoint import load_checkpoint, model_from_checkpoint
    from .cloud_preview import render_cloud_preview
    from .data import colmap
    from .data.view_selection import covisibility_scores, select_covisible_views
    from .distributed import choose_device
    from .fusion import fuse_depth_maps
    from .infer import write_outputs
    from .ply import write_ply

    names = colmap.list_images(args.images)
    if len(names) < 2:
        raise ValueError(f"{args.images}: {len(names)} image(s); reconstruct needs at least 2 "
                         "overlapping photos (JPEG or PNG), 10 or more for a complete cloud")
    if args.num_sources < 1 or args.batch_size < 1 or args.min_views < 1:
        raise ValueError("--num-sources, --batch-size and --min-views must be >= 1")
    device = choose_device(args.device)
    checkpoint = checkpoint_or_shipped(args.checkpoint, "reconstruct")
    net, config = model_from_checkpoint(load_checkpoint(checkpoint), ops=args.ops,
                                        path=checkpoint)
    net.to(device)
    out_dir = args.out_dir
    timings, start = {}, time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal start
        timings[stage] = round(time.perf_counter() - start, 2)
        print(f"{stage}: {timings[stage]:.1f} s")
        start = time.perf_counter()

    model_dir = args.colmap or colmap.run_sfm(args.images, out_dir, args.camera_model,
                                              args.matcher, seed=args.seed)
    image_dir = args.images
    if not colmap.is_pinhole_model(model_dir):
        model_dir, image_dir = colmap.undistort_model(model_dir, image_dir,
                                                      out_dir / "undistorted")
    views = colmap.read_colmap_model(model_dir, image_dir)
    print(f"{len(views)} of {len(names)} images registered, {len(views.points)} sparse points")
    lap("sfm")

    num_sources = min(args.num_sources, len(views) - 1)
    scores = covisibility_scores(torch.from_numpy(views.points), torch.from_numpy(views.poses),
                                 [torch.from_numpy(v) for v in views.visibility])
    sources = select_covisible_views(scores, num_sources).tolist()
    height, width = views.sizes[0]
    size = args.size or colmap.fit_size(int(height), int(width), args.max_size)
    images, K = colmap.load_views(views, size)
    prepared = [colmap.view_sample(views, images, K, i, sources[i], config.model.mindepth)
                for i in range(len(views))]
    lap("setup")

    depths = torch.zeros(len(views), *size)
    normals = torch.zeros(len(views), 3, *size) if config.model.with_nnet else None
    confidence = torch.zeros(len(views), *size)

    def on_view(i: int, output) -> None:
        sample, scale = prepared[i]
        output = _scaled(output, scale)
        write_outputs(out_dir / "views" / Path(views.names[i]).with_suffix(""), sample, output,
                      config.model.num_planes * config.model.mindepth / scale)
        depths[i] = output.final_depth[0, 0]
        if normals is not None:
            normals[i] = output.final_normal[0]
        confidence[i] = output.probability[0].amax(0)

    predict_views(net, [s for s, _ in prepared], device, args.amp, args.batch_size, on_view,
                  not args.no_progress)
    lap("depth")

    min_views = min(args.min_views, num_sources)
    cloud = fuse_depth_maps(depths, K, torch.from_numpy(views.poses), images, sources,
                            normals, confidence, min_views, args.max_reprojection,
                            args.max_relative_depth, args.min_confidence)
    write_ply(out_dir / "fused.ply", cloud.points, cloud.colors, cloud.normals)
    render_cloud_preview(out_dir / "preview.png", cloud.points, cloud.colors, views.poses)
    lap("fusion")
    summary = {}
    if args.colmap_workspace or args.mesh:
        from .colmap_route import run_colmap_stages
        summary = run_colmap_stages(out_dir, views, model_dir, depths, normals, K, sources,
                                    confidence >= args.min_confidence, args.colmap_workspace,
                                    args.mesh, lap)
    (out_dir / "timings.json").write_text(json.dumps(
        {"images": len(names), "registered": len(views), "size": list(size),
         "seconds": timings, **summary}, indent=2))
    print(f"wrote {out_dir / 'fused.ply'} ({len(cloud.points):,} points, agreeing with "
          f">= {min_views} of {num_sources} sources) and {out_dir / 'preview.png'}")
    return 0
