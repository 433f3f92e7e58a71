"""``nassd infer``: depth, normals, confidence and a point cloud for one reference image.

Inputs are either files — a reference image, source images, ``K`` as a 3x3 text matrix and one
``src_T_ref`` pose per source (4x4 or 3x4 text, ``X_src = R X_ref + t``) — or a DeMoN scene
folder and a frame of it. Outputs (``--out-dir``)::

    depth.npy / depth.png            (H, W) float32 metres / map with a colour bar in metres
    normal.npy / normal.png          (3, H, W) camera-frame unit normals / RGB of (x, -y, -z)
                                     with its legend sphere
    confidence.npy / confidence.png  the largest plane probability per pixel, in [0, 1]
    points.ply                       coloured 3D points in reference-camera coordinates

The ``.npy`` arrays are the results; the figures (PNG, or ``--figure-format``) are for looking.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nassd.commands.options import add_planes_option, add_run_options, size_argument
from nassd.data.datasets import network_size, resize_sample
from nassd.data.user_scene import sample_from_files, sample_from_scene
from nassd.models.inference import (FastInference, fast_inference, format_stage_times,
                                    run_model, to_device)
from nassd.mvs.colmap import fit_size
from nassd.mvs.view_outputs import write_outputs
from nassd.pictures.figure_options import add_format_option
from nassd.runtime.distributed import choose_device
from nassd.runtime.user_errors import smaller_size_on_out_of_memory, writable_dir
from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint
from nassd.training.shipped import SHIPPED_MODEL_SIZE, checkpoint_or_shipped


def add_infer_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "infer", help="depth, normals, confidence and a point cloud from posed images",
        description="Run a trained model on one reference image and its source views, given "
                    "as files (--ref, --src, --K, --poses) or as a DeMoN scene folder "
                    "(--scene, --ref-frame).")
    parser.add_argument("--checkpoint", type=Path,
                        help="a trained nassd checkpoint (default: the shipped model)")
    parser.add_argument("--ref", type=Path, help="reference image")
    parser.add_argument("--src", type=Path, nargs="+", default=[], help="source image(s)")
    parser.add_argument("--K", type=Path, help="3x3 intrinsics text file (pixels of --ref)")
    parser.add_argument("--poses", type=Path, nargs="+", default=[],
                        help="one 4x4 (or 3x4) src_T_ref text file per source image")
    parser.add_argument("--scene", type=Path, help="a DeMoN scene folder instead of the files")
    parser.add_argument("--ref-frame", type=int, default=0, help="reference frame of --scene")
    parser.add_argument("--src-frames", type=int, nargs="+", help="source frames of --scene "
                        "(default: all the others)")
    parser.add_argument("--size", type=size_argument, help="resize the inputs to HxW "
                        "(default: with --checkpoint the image size rounded down to multiples "
                        "of 4; with the shipped model, its longest side at 320, the size it "
                        "was trained at)")
    parser.add_argument("--min-confidence", type=float, default=0.0,
                        help="leave points under this confidence out of points.ply")
    parser.add_argument("--out-dir", type=Path, default=Path("nassd_infer"), help="output folder")
    add_format_option(parser)
    add_planes_option(parser)
    add_run_options(parser, fast=True)
    parser.set_defaults(func=run_infer)
    return parser


def run_infer(args: argparse.Namespace) -> int:
    writable_dir(args.out_dir)
    checkpoint = checkpoint_or_shipped(args.checkpoint, "infer")
    if args.scene is not None:
        sample = sample_from_scene(args.scene, args.ref_frame, args.src_frames)
    else:
        missing = [flag for flag, value in (("--ref", args.ref), ("--src", args.src),
                                            ("--K", args.K), ("--poses", args.poses)) if not value]
        if missing:
            raise ValueError(f"give --scene DIR, or all of --ref, --src, --K and --poses "
                             f"(missing {', '.join(missing)})")
        sample = sample_from_files(args.ref, args.src, args.K, args.poses)
    height, width = sample["ref_image"].shape[-2:]
    size = args.size
    if size is None and args.checkpoint is None:
        size = fit_size(height, width, max(SHIPPED_MODEL_SIZE))
    sample = resize_sample(sample, network_size(height, width, max_size=size))
    device = choose_device(args.device)
    model, config = model_from_checkpoint(load_checkpoint(checkpoint), ops=args.ops,
                                          path=checkpoint, num_planes=args.planes)
    model.to(device)
    batch = to_device({k: v[None] for k, v in sample.items()}, device)
    if args.fast:
        model = fast_inference(model, device)
    height, width = sample["ref_image"].shape[-2:]
    with smaller_size_on_out_of_memory(f"{height}x{width} images"):
        output = run_model(model, batch, args.amp, return_probability=True)
    if isinstance(model, FastInference):
        print(f"time per stage (includes compilation): {format_stage_times(model.stage_times(0))}")
    written = write_outputs(args.out_dir, sample, output,
                            config.model.mindepth * config.model.num_planes, args.min_confidence,
                            args.figure_format)
    print(f"wrote {', '.join(written)} to {args.out_dir}")
    return 0
