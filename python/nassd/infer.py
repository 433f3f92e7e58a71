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
from typing import Optional

import numpy as np
import torch

from .checkpoint import load_checkpoint, model_from_checkpoint
from .config import parse_size
from .data import read_scene
from .data.camera_checks import check_intrinsics, check_rigid
from .data.geometry import backproject, relative_pose
from .data.io import read_matrix, read_text_rows
from .data.sample import load_image
from .datasets import network_size, resize_sample
from .distributed import choose_device
from .evaluate import run_model, to_device
from .models.inference import FastInference, fast_inference, format_stage_times
from .pictures import (add_format_option, depth_panel, depth_range, map_figure, normal_panel,
                       probability_panel, save_figure)
from .ply import write_ply
from .run_options import add_run_options
from .shipped import checkpoint_or_shipped
from .user_errors import smaller_size_on_out_of_memory, writable_dir


def read_pose(path: str | Path) -> torch.Tensor:
    """A (4, 4) ``src_T_ref`` from a text file of a 4x4 or 3x4 matrix; must be finite and
    rigid (a rotation and a translation; a 4x4's last row (0, 0, 0, 1))."""
    rows = read_text_rows(path, 4)
    if rows.shape[0] not in (3, 4) or not np.isfinite(rows).all():
        raise ValueError(f"{path}: expected a finite 4x4 or 3x4 pose matrix, got "
                         f"{rows.shape[0]} rows")
    if rows.shape[0] == 4 and not np.array_equal(rows[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{path}: the last row of a 4x4 pose must be 0 0 0 1, got "
                         f"{' '.join(f'{v:g}' for v in rows[3])}")
    pose = np.eye(4)
    pose[:rows.shape[0]] = rows
    return torch.from_numpy(check_rigid(pose, str(path))).float()


def load_sources(paths: list, ref_path, ref_image: torch.Tensor) -> torch.Tensor:
    """The source images, (S,3,H,W); each must have the reference's size, as in training and
    evaluation: the views share one K, which a resized image would no longer fit."""
    images = [load_image(p) for p in paths]
    for path, image in zip(paths, images):
        if image.shape != ref_image.shape:
            raise ValueError(f"source image {path} is {image.shape[1]}x{image.shape[2]} but the "
                             f"reference {ref_path} is {ref_image.shape[1]}x"
                             f"{ref_image.shape[2]}: the views share one K, so they must have "
                             "one size (resize them, and K, beforehand)")
    return torch.stack(images)


def sample_from_files(ref: Path, srcs: list[Path], K_path: Path, poses: list[Path]) -> dict:
    if len(srcs) != len(poses):
        raise ValueError(f"--src gives {len(srcs)} images but --poses {len(poses)} poses: "
                         "one src_T_ref pose file per source image")
    ref_image = load_image(ref)
    src_images = load_sources(srcs, ref, ref_image)
    K = torch.from_numpy(check_intrinsics(read_matrix(K_path, (3, 3)), str(K_path))).float()
    return {"ref_image": ref_image, "src_images": src_images, "K": K,
            "src_T_ref": torch.stack([read_pose(p) for p in poses])}


def sample_from_scene(scene_dir: Path, ref_frame: int, src_frames: Optional[list[int]]) -> dict:
    scene = read_scene(scene_dir)
    count = len(scene.frames)
    if not 0 <= ref_frame < count:
        raise ValueError(f"--ref-frame {ref_frame}: {scene_dir} has frames 0..{count - 1}")
    sources = src_frames if src_frames else [i for i in range(count) if i != ref_frame]
    for i in sources:
        if not 0 <= i < count or i == ref_frame:
            raise ValueError(f"--src-frames: {i} is not another frame of {scene_dir} "
                             f"(0..{count - 1})")
    ref_image = load_image(scene.images[ref_frame])
    poses = [relative_pose(scene.poses[j], scene.poses[ref_frame]) for j in sources]
    return {"ref_image": ref_image,
            "src_images": load_sources([scene.images[j] for j in sources],
                                       scene.images[ref_frame], ref_image),
            "K": torch.from_numpy(scene.K).float(),
            "src_T_ref": torch.from_numpy(np.stack(poses)).float()}


def write_outputs(out_dir: Path, sample: dict, output, max_depth: float,
                  min_confidence: float = 0.0, fmt: str = "png") -> dict[str, Path]:
    """Write the files listed in the module docstring; returns them by name."""
    out_dir.mkdir(parents=True, exist_ok=True)
    depth = output.final_depth[0, 0].float().cpu().numpy()
    confidence = output.probability[0].float().amax(0).cpu().numpy()
    arrays = {"depth": depth, "confidence": confidence}
    figures = {"depth": map_figure(depth_panel, depth, depth_range(depth), title="depth"),
               "confidence": map_figure(probability_panel, confidence, "confidence",
                                        "largest plane probability")}
    if output.final_normal is not None:
        arrays["normal"] = output.final_normal[0].float().cpu().numpy()
        figures["normal"] = map_figure(normal_panel, arrays["normal"], title="normals")
    written = {}
    for name, value in arrays.items():
        written[f"{name}.npy"] = out_dir / f"{name}.npy"
        np.save(written[f"{name}.npy"], value.astype(np.float32))
    for name, figure in figures.items():
        path = save_figure(figure, out_dir / name, fmt)
        written[path.name] = path
    keep = np.isfinite(depth) & (depth > 0) & (depth <= max_depth) & (confidence >= min_confidence)
    points = backproject(torch.from_numpy(depth).double()[None, None], sample["K"].double()[None])
    points = points[0].permute(1, 2, 0).numpy()[keep].astype(np.float32)
    image = sample["ref_image"].permute(1, 2, 0).numpy()
    colors = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)[keep]
    write_ply(out_dir / "points.ply", points, colors)
    written["points.ply"] = out_dir / "points.ply"
    return written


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
    parser.add_argument("--size", type=parse_size, help="resize the inputs to HxW "
                        "(default: the image size rounded down to multiples of 4)")
    parser.add_argument("--min-confidence", type=float, default=0.0,
                        help="leave points under this confidence out of points.ply")
    parser.add_argument("--out-dir", type=Path, default=Path("nassd_infer"), help="output folder")
    add_format_option(parser)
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
    sample = resize_sample(sample, network_size(*sample["ref_image"].shape[-2:],
                                                max_size=args.size))
    device = choose_device(args.device)
    model, config = model_from_checkpoint(load_checkpoint(checkpoint), ops=args.ops,
                                          path=checkpoint)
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
