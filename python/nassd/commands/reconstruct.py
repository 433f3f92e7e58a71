"""``nassd reconstruct``: the command-line front of :func:`nassd.mvs.reconstruct`."""

from __future__ import annotations

import argparse
from pathlib import Path

from nassd.commands.options import add_planes_option, add_run_options, size_argument
from nassd.mvs.reconstruct import reconstruct
from nassd.runtime.distributed import choose_device
from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint
from nassd.training.shipped import SHIPPED_MODEL_SIZE, checkpoint_or_shipped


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
    parser.add_argument("--metric", action="store_true",
                        help="the --colmap model's poses are in metres (depths are then "
                             "labelled m; otherwise SfM units, SfM's scale being arbitrary)")
    parser.add_argument("--matcher", choices=("auto", "exhaustive", "sequential"),
                        default="auto", help="SfM matching (auto: exhaustive up to 50 images)")
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL",
                        help="COLMAP camera model SfM estimates (default SIMPLE_RADIAL)")
    parser.add_argument("--num-sources", type=int, default=4,
                        help="source views per view (at most the image count - 1)")
    parser.add_argument("--max-size", type=int,
                        help="longest side of the network input (default 640; with the "
                             "shipped model 320, the size it was trained at)")
    parser.add_argument("--size", type=size_argument, help="network input HxW (overrides --max-size)")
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
    add_planes_option(parser)
    add_run_options(parser)
    parser.add_argument("--seed", type=int, default=0, help="SfM's random seed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--verbose", action="store_true", help="show pycolmap's log")
    parser.set_defaults(func=run_reconstruct)
    return parser


def run_reconstruct(args: argparse.Namespace) -> int:
    device = choose_device(args.device)
    checkpoint = checkpoint_or_shipped(args.checkpoint, "reconstruct")
    max_size = args.max_size or (640 if args.checkpoint else max(SHIPPED_MODEL_SIZE))
    net, config = model_from_checkpoint(load_checkpoint(checkpoint), ops=args.ops,
                                        path=checkpoint, num_planes=args.planes)
    reconstruct(args.images, args.out_dir, net.to(device), config, device,
                colmap_model=args.colmap, matcher=args.matcher, camera_model=args.camera_model,
                num_sources=args.num_sources, size=args.size, max_size=max_size,
                batch_size=args.batch_size, min_views=args.min_views,
                max_reprojection=args.max_reprojection,
                max_relative_depth=args.max_relative_depth,
                min_confidence=args.min_confidence, amp=args.amp, seed=args.seed,
                colmap_workspace=args.colmap_workspace, mesh=args.mesh, metric=args.metric,
                verbose=args.verbose, progress=not args.no_progress)
    return 0
