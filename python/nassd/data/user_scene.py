"""A sample from a user's files: posed images given one by one, or a frame of a DeMoN scene.

What ``nassd infer`` reads: a reference image, source images of the same size, ``K`` as a 3x3
text matrix and one ``src_T_ref`` pose per source (4x4 or 3x4 text, ``X_src = R X_ref + t``,
DESIGN.md §2) — or a DeMoN scene folder and the frames to use.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch

from nassd.data.camera_checks import check_intrinsics, check_rigid
from nassd.data.demon import read_scene
from nassd.data.geometry import relative_pose
from nassd.data.io import read_matrix, read_text_rows
from nassd.data.sample import load_image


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
