"""Datasets in the DeMoN layout, as prepared by DPSNet for SUN3D, RGB-D, Scenes11 and MVS.

Layout::

    <root>/train.txt, test.txt      scene folder names, one per line
    <root>/<scene>/NNNN.jpg|png     frames (JPEG in the DPSNet release; PNG accepted, lossless)
    <root>/<scene>/NNNN.npy         (H, W) float32 z-depth in metres, 0 where unknown
    <root>/<scene>/cam.txt          3x3 K in pixels, shared by the frames
    <root>/<scene>/poses.txt        one line per frame: row-major 3x4 world-to-camera [R|t]
    <root>/<scene>/NNNN_labels.npy  optional (H, W) uint8 region flags (sample.LABEL_*)
    <root>/../new_normals/<scene>/NNNN_normal.npy  optional normals, NAS format, as the NAS
                                    release extracts them beside train/ and test/ ...
    <root>/new_normals/<scene>/NNNN_normal.npy     ... or inside the root (nassd synth)

Each frame in turn is the reference; its sources are the scene's other frames, or the
``num_sources`` best of them by the view-selection score (view_selection.py), scored with points
of the reference depth. ``src_T_ref = P_src P_ref^-1`` for world-to-camera poses P.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from .geometry import relative_pose, to_homogeneous_pose
from .io import PathLike, read_matrix, read_npy, read_text_rows
from .normal_files import find_nas_normal, nas_normal_dirs, read_nas_normal
from .sample import load_image, make_sample
from .view_selection import points_from_depth, select_source_views

_FRAME = re.compile(r"^(\d+)\.(jpg|png)$")


@dataclass
class DemonScene:
    """One scene folder: frame names and image paths in order, K (3, 3), poses (F, 4, 4)."""

    path: Path
    frames: list[str]
    images: list[Path]
    K: np.ndarray
    poses: np.ndarray


def read_scene(scene_dir: PathLike) -> DemonScene:
    """Index a DeMoN scene folder, checking that it is complete (poses may be non-finite)."""
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise FileNotFoundError(f"no such scene folder: {scene_dir}")
    found: dict[str, Path] = {}
    for path in scene_dir.iterdir():
        match = _FRAME.match(path.name)
        if match is None:
            continue
        if match.group(1) in found:
            raise ValueError(f"{scene_dir}: frame {match.group(1)} has both a .jpg and a .png")
        found[match.group(1)] = path
    if not found:
        raise ValueError(f"{scene_dir}: no NNNN.jpg or NNNN.png frames")
    frames = sorted(found, key=int)
    K = read_matrix(scene_dir / "cam.txt", (3, 3))
    rows = read_text_rows(scene_dir / "poses.txt", 12)
    if len(rows) != len(frames):
        raise ValueError(f"{scene_dir / 'poses.txt'}: {len(rows)} poses for {len(frames)} frames")
    poses = to_homogeneous_pose(rows.reshape(-1, 3, 4))
    return DemonScene(scene_dir, frames, [found[f] for f in frames], K, poses)


def scene_list(root: PathLike, split: str) -> list[Path]:
    """Scene folders named in ``<root>/<split>.txt``."""
    list_file = Path(root) / f"{split}.txt"
    if not list_file.is_file():
        raise FileNotFoundError(f"no scene list {list_file}")
    return [Path(root) / name.strip() for name in list_file.read_text().splitlines() if name.strip()]


class DemonDataset(torch.utils.data.Dataset):
    """Reference/source samples (see sample.py) from DeMoN-layout scenes.

    Args:
        source: a dataset root holding ``<split>.txt``, or a sequence of scene folders.
        split: the scene list to read from a root (``"train"`` or ``"test"``).
        num_sources: S, the number of source views per sample. ``None`` takes all the other
            frames in frame order, which needs every scene to give the same S (checked);
            an integer takes the S best by view score, and frames with fewer candidates are
            skipped with a warning.
        transform: called on each sample dict (e.g. augment.RandomScaleCrop).
        require_normals: make a sample without a normal file an error (below).

    Frames with a non-finite pose are skipped with a warning, as references and as sources.

    Normals: a data set that has a ``new_normals`` folder (either place of
    :func:`~nassd.data.normal_files.nas_normal_dirs`) should have a normal file for every
    sample. Samples without one are counted and reported in a warning (an error with
    ``require_normals``, which also makes a data set without normals an error); they yield a
    zero normal map ("no normal"), so batches still collate. ``samples_with_normals`` is the
    number of samples that carry normals.
    """

    def __init__(self, source: PathLike | Sequence[PathLike], split: str = "train",
                 num_sources: int | None = None, transform: Callable[[dict], dict] | None = None,
                 require_normals: bool = False):
        if isinstance(source, (str, Path)):
            scene_dirs = scene_list(source, split)
        else:
            scene_dirs = [Path(s) for s in source]
        if num_sources is not None and num_sources < 1:
            raise ValueError(f"num_sources must be >= 1, got {num_sources}")
        self.num_sources = num_sources
        self.transform = transform
        self.scenes = [read_scene(d) for d in scene_dirs]
        self.samples: list[tuple[DemonScene, int, list[int]]] = []
        for scene in self.scenes:
            self._index(scene)
        if num_sources is None and len({len(s[2]) for s in self.samples}) > 1:
            raise ValueError("scenes give different numbers of source frames; pass num_sources")
        self.normal_files = [find_nas_normal(scene.path, scene.frames[ref])
                             for scene, ref, _ in self.samples]
        self.samples_with_normals = sum(path is not None for path in self.normal_files)
        self._check_normals(require_normals)

    def _check_normals(self, required: bool) -> None:
        """Count the samples that should have a normal file and have none; warn or raise."""
        expected = {scene.path: any(d.parent.is_dir() for d in nas_normal_dirs(scene.path))
                    for scene in self.scenes}
        missing = [i for i, (path, (scene, _, _)) in enumerate(zip(self.normal_files, self.samples))
                   if path is None and (required or expected[scene.path])]
        if not missing:
            return
        scene, ref, _ = self.samples[missing[0]]
        places = " or ".join(str(d / f"{scene.frames[ref]}_normal.npy")
                             for d in nas_normal_dirs(scene.path))
        message = (f"{len(missing)} of {len(self.samples)} samples have no normal file "
                   f"(the first: {places})")
        if required:
            raise FileNotFoundError(f"{message}; every sample needs one (--require-normals)")
        warnings.warn(f"{message}; they train without normal supervision "
                      "(--require-normals makes this an error)", stacklevel=3)

    def _index(self, scene: DemonScene) -> None:
        finite = [bool(np.isfinite(P).all()) for P in scene.poses]
        for i, ok in enumerate(finite):
            if not ok:
                warnings.warn(f"{scene.path / 'poses.txt'}: frame {scene.frames[i]} has a "
                              "non-finite pose; skipped", stacklevel=3)
        for i in (i for i, ok in enumerate(finite) if ok):
            candidates = [j for j, ok in enumerate(finite) if ok and j != i]
            if not candidates or (self.num_sources and len(candidates) < self.num_sources):
                warnings.warn(f"{scene.path}: frame {scene.frames[i]} has {len(candidates)} "
                              f"source candidates; skipped", stacklevel=3)
                continue
            self.samples.append((scene, i, candidates))

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        try:
            return self._sample(index)
        except torch.linalg.LinAlgError as error:  # K^-1 of view selection and normals
            scene, ref, _ = self.samples[index]
            raise ValueError(
                f"{scene.path / 'cam.txt'}: K cannot be inverted (fx={scene.K[0, 0]:g}, "
                f"fy={scene.K[1, 1]:g}), so the pixels of frame {scene.frames[ref]} (sample "
                f"#{index}) have no rays; fx and fy must be non-zero focal lengths in "
                "pixels") from error

    def _sample(self, index: int) -> dict:
        scene, ref, candidates = self.samples[index]
        ref_image = load_image(scene.images[ref])
        size = tuple(ref_image.shape[-2:])
        K = torch.from_numpy(scene.K)
        depth = self._depth(scene, ref, size)
        poses = torch.from_numpy(np.stack([relative_pose(scene.poses[j], scene.poses[ref])
                                           for j in candidates]))
        if self.num_sources is not None:
            chosen = select_source_views(points_from_depth(depth, K), poses, self.num_sources,
                                         K, size)
        else:
            chosen = torch.arange(len(candidates))
        src_images = []
        for c in chosen.tolist():
            image = load_image(scene.images[candidates[c]])
            if tuple(image.shape[-2:]) != size:
                raise ValueError(f"{scene.images[candidates[c]]}: size {tuple(image.shape[-2:])} "
                                 f"differs from the reference's {size}")
            src_images.append(image)
        labels_path = scene.path / f"{scene.frames[ref]}_labels.npy"
        sample = make_sample(
            ref_image, torch.stack(src_images), K, poses[chosen], depth,
            normal=self._normal(index, K, size),
            labels=self._labels(labels_path, size) if labels_path.is_file() else None)
        return self.transform(sample) if self.transform is not None else sample

    def _normal(self, index: int, K: torch.Tensor, size: tuple[int, int]) -> torch.Tensor | None:
        """The sample's normals; zeros ("no normal") for a sample without a file in a data set
        with normals, so that every sample of a batch has the key."""
        path = self.normal_files[index]
        if path is not None:
            return read_nas_normal(path, K, size)
        return torch.zeros(3, *size) if self.samples_with_normals else None

    @staticmethod
    def _depth(scene: DemonScene, ref: int, size: tuple[int, int]) -> torch.Tensor:
        path = scene.path / f"{scene.frames[ref]}.npy"
        depth = read_npy(path, ndim=2)
        if depth.shape != size:
            raise ValueError(f"{path}: depth of shape {depth.shape} for an image of {size}")
        depth = torch.from_numpy(depth.astype(np.float32))
        return torch.where(torch.isfinite(depth) & (depth > 0), depth, 0.0).unsqueeze(0)

    @staticmethod
    def _labels(path: Path, size: tuple[int, int]) -> torch.Tensor:
        labels = read_npy(path, ndim=2)
        if labels.shape != size or labels.dtype != np.uint8:
            raise ValueError(f"{path}: expected {size} uint8 labels, got {labels.shape} {labels.dtype}")
        return torch.from_numpy(labels).unsqueeze(0)
