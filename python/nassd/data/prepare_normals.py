"""Ground-truth normals for a DeMoN-layout data set, fitted to its depth maps (NAS's format).

``nassd prepare-normals DATA_DIR``: for every frame of the scenes listed in ``train.txt`` and
``test.txt``, :func:`~nassd.data.normals.normals_from_depth` written as
``DATA_DIR/new_normals/<scene>/<NNNN>_normal.npy`` (:mod:`nassd.data.normal_files`).
"""
from __future__ import annotations

from pathlib import Path

import torch
from tqdm import tqdm

from nassd.data.demon import read_scene
from nassd.data.io import read_npy
from nassd.data.normal_files import nas_normal_path, write_nas_normal
from nassd.data.normals import normals_from_depth


def prepare_normals(data_dir: Path, window: int = 7, overwrite: bool = False,
                    progress: bool = True) -> int:
    """Write the normal maps of every listed scene's frames; returns how many were written
    (existing files are kept unless ``overwrite``)."""
    names = []
    for split in ("train", "test"):
        list_file = data_dir / f"{split}.txt"
        if list_file.is_file():
            names += [n.strip() for n in list_file.read_text().splitlines() if n.strip()]
    if not names:
        raise FileNotFoundError(f"{data_dir}: no scenes in train.txt or test.txt")
    written = 0
    for name in tqdm(sorted(set(names)), desc="scenes", unit="scene", disable=not progress):
        scene = read_scene(data_dir / name)
        K = torch.from_numpy(scene.K)
        for frame in scene.frames:
            out = nas_normal_path(scene.path, frame)
            if out.exists() and not overwrite:
                continue
            depth = torch.from_numpy(read_npy(scene.path / f"{frame}.npy", ndim=2)).float()
            write_nas_normal(out, normals_from_depth(depth[None], K, window=window))
            written += 1
    return written
