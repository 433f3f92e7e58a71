"""ScanNet scenes as exported by its SensReader.

Layout of a scene folder::

    color/<i>.jpg                      RGB frames (1296x968)
    depth/<i>.png                      uint16 depth in millimetres, 0 = no value (640x480)
    pose/<i>.txt                       4x4 camera-to-world; -inf rows where tracking failed
    intrinsic/intrinsic_depth.txt      4x4, K of the depth camera in its top-left 3x3

Colour is resized to the depth resolution and K is the depth camera's, as is usual for ScanNet
multi-view depth training (the exported colour and depth frames are registered).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from nassd.data.io import PathLike, read_matrix, read_png16, read_text_rows
from nassd.data.sample import load_image, make_sample
from nassd.data.view_selection import points_from_depth, select_source_views


def read_scannet_pose(path: PathLike) -> np.ndarray:
    """A (4, 4) camera-to-world pose; may be non-finite (ScanNet marks lost tracking with -inf)."""
    pose = read_text_rows(path, 4)
    if pose.shape != (4, 4):
        raise ValueError(f"{path}: expected a 4x4 pose, got {pose.shape[0]} rows")
    return pose


class ScanNetDataset(torch.utils.data.Dataset):
    """Reference/source samples from ScanNet scene folders.

    Every ``frame_step``-th frame with a finite pose is a reference; its ``num_sources`` sources
    are the best by view score among the kept frames at most ``search_radius`` steps away.
    Frames with a non-finite pose, or too few candidates, are skipped with a warning.

    Args:
        scene_dirs: ScanNet scene folders (``scans/sceneXXXX_XX``).
        num_sources: S. frame_step: frame subsampling. search_radius: candidate window, in steps.
        transform: called on each sample dict.
    """

    samples_with_normals = 0          # no ground-truth normals in this data set

    def __init__(self, scene_dirs: Sequence[PathLike], num_sources: int = 2, frame_step: int = 10,
                 search_radius: int = 5, transform: Callable[[dict], dict] | None = None):
        if num_sources < 1 or frame_step < 1 or search_radius < 1:
            raise ValueError("num_sources, frame_step and search_radius must be >= 1")
        self.num_sources, self.transform = num_sources, transform
        self.samples: list[tuple[Path, np.ndarray, list[int], np.ndarray, int, list[int]]] = []
        for scene_dir in map(Path, scene_dirs):
            self._index(scene_dir, frame_step, search_radius)

    def _index(self, scene_dir: Path, frame_step: int, search_radius: int) -> None:
        color_dir = scene_dir / "color"
        if not color_dir.is_dir():
            raise FileNotFoundError(f"no such folder: {color_dir}")
        frames = sorted((int(p.stem) for p in color_dir.glob("*.jpg") if p.stem.isdigit()))
        frames = frames[::frame_step]
        K = read_matrix(scene_dir / "intrinsic" / "intrinsic_depth.txt", (4, 4))[:3, :3]
        poses = np.stack([read_scannet_pose(scene_dir / "pose" / f"{f}.txt") for f in frames])
        finite = [bool(np.isfinite(P).all()) for P in poses]
        for i in np.flatnonzero(~np.array(finite)):
            warnings.warn(f"{scene_dir / 'pose' / f'{frames[i]}.txt'}: non-finite pose; skipped",
                          stacklevel=3)
        for i in (i for i, ok in enumerate(finite) if ok):
            window = range(max(0, i - search_radius), min(len(frames), i + search_radius + 1))
            candidates = [j for j in window if j != i and finite[j]]
            if len(candidates) < self.num_sources:
                warnings.warn(f"{scene_dir}: frame {frames[i]} has {len(candidates)} source "
                              "candidates; skipped", stacklevel=3)
                continue
            self.samples.append((scene_dir, K, frames, poses, i, candidates))

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        scene_dir, K, frames, poses, ref, candidates = self.samples[index]
        depth_path = scene_dir / "depth" / f"{frames[ref]}.png"
        depth = torch.from_numpy(read_png16(depth_path).astype(np.float32) / 1000.0)[None]
        size = tuple(depth.shape[-2:])
        K_tensor = torch.from_numpy(K)
        # src_T_ref = (world_T_src)^-1 world_T_ref
        src_T_refs = torch.from_numpy(np.stack([np.linalg.solve(poses[j], poses[ref])
                                                for j in candidates]))
        chosen = select_source_views(points_from_depth(depth, K_tensor), src_T_refs,
                                     self.num_sources, K_tensor, size)
        src_images = torch.stack([load_image(scene_dir / "color" / f"{frames[candidates[c]]}.jpg", size)
                                  for c in chosen.tolist()])
        sample = make_sample(load_image(scene_dir / "color" / f"{frames[ref]}.jpg", size),
                             src_images, K_tensor, src_T_refs[chosen], depth)
        return self.transform(sample) if self.transform is not None else sample
