"""Ground-truth normals for a DeMoN-layout data set, fitted to its depth maps (NAS's format).

``nassd prepare-normals DATA_DIR``: for every frame of the scenes listed in ``train.txt`` and
``test.txt`` (without either list: of every sub-folder holding a ``cam.txt``, as in a folder of
samples such as ``data/demon_samples``), :func:`~nassd.data.normals.normals_from_depth` written as
``DATA_DIR/new_normals/<scene>/<NNNN>_normal.npy`` (:mod:`nassd.data.normal_files`).
"""
from __future__ import annotations

from pathlib import Path

import torch
from tqdm import tqdm

from nassd.data.demon import read_scene, scene_list
from nassd.data.io import read_npy
from nassd.data.normal_files import nas_normal_path, write_nas_normal
from nassd.data.normals import normals_from_depth


def prepare_normals(data_dir: Path, window: int = 7, overwrite: bool = False,
                    progress: bool = True) -> int:
    """Write the normal maps of every listed scene's frames; returns how many were written
    (existing files are kept unless ``overwrite``)."""
    scene_dirs = []
    for split in ("train", "test"):
        if (data_dir / f"{split}.txt").is_file():
            scene_dirs += scene_list(data_dir, split)  # names that leave data_dir are refused
    if not scene_dirs:  # a folder of samples, read as the data set readers read it
        scene_dirs = [p for p in Path(data_dir).iterdir() if (p / "cam.txt").is_file()]
    if not scene_dirs:
        raise FileNotFoundError(f"{data_dir}: no scenes in train.txt or test.txt, and no scene "
                                "folders (with cam.txt)")
    written = 0
    for scene_dir in tqdm(sorted(set(scene_dirs)), desc="scenes", unit="scene",
                          disable=not progress):
        scene = read_scene(scene_dir)
        K = torch.from_numpy(scene.K)
        for frame in scene.frames:
            out = nas_normal_path(scene.path, frame)
            if out.exists() and not overwrite:
                continue
            depth = torch.from_numpy(read_npy(scene.path / f"{frame}.npy", ndim=2)).float()
            write_nas_normal(out, normals_from_depth(depth[None], K, window=window))
            written += 1
    return written
