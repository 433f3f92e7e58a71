"""ScanNet as the NAS release lays it out, with its fixed reference/source pairs (``new_orders``).

Layout under ``root`` (the release's ``scannet/`` folder)::

    new_orders/<split>/<split>new_orders_v.list   pair list, one pair a line (below)
    <split>/<scene>/color/<frame>.jpg             RGB frame
    <split>/<scene>/depth/<frame>.npy             depth in millimetres, 0 = no value
                                                  (a 16-bit <frame>.png is read too)
    <split>/<scene>/pose/<frame>.txt              4x4 camera-to-world
    <split>/<scene>/intrinsic/intrinsic_depth.txt 4x4, K in its top-left 3x3
    normals/<split>/<scene>/<frame>_normal.npy    optional normals, NAS format (normal_files.py)

A line of the pair list is two space-separated fields, the reference and the source frame's
name. The reference field is read as NAS's loader reads it (NAS data_loader.py,
``SequenceFolder.crawl_folders``, ``dataset == 'scannet'``): the scene is the field without
its first 2 and last 9 characters (``./<scene>/`` ...), the frame the first 4 of those last 9
(the other 5 are not read). Pairs are taken in the order of the sorted reference fields, as
the loader sorts them. Colour is resized to the depth resolution; ``src_T_ref`` is
``(world_T_src)^-1 world_T_ref``. Pairs with a non-finite pose are skipped with a warning (NAS
skips them at test time).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from nassd.data.io import PathLike, read_matrix, read_npy, read_png16
from nassd.data.normal_files import NORMAL_DECODINGS, read_nas_normal
from nassd.data.sample import load_image, make_sample
from nassd.data.scannet import read_scannet_pose


def nas_pair_list_path(root: PathLike, split: str) -> Path:
    """``<root>/new_orders/<split>/<split>new_orders_v.list``, where the release keeps a split's pairs."""
    return Path(root) / "new_orders" / split / f"{split}new_orders_v.list"


def read_nas_pair_list(path: PathLike) -> list[tuple[str, str, str]]:
    """The (scene, reference frame, source frame) of every line, sorted by the reference field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such pair list: {path}")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        fields = line.split(" ")
        if len(fields) < 2 or len(fields[0]) < 12 or not fields[1]:
            raise ValueError(f"{path}:{number}: expected './<scene>/' + a 4-character frame "
                             f"+ 5 characters, a space and the source frame, got {line!r}")
        rows.append((fields[0], fields[1]))
    rows.sort(key=lambda row: row[0])
    return [(reference[2:-9].rstrip("/"), reference[-9:-5], source) for reference, source in rows]


class NASScanNetDataset(torch.utils.data.Dataset):
    """Reference/source samples (S = 1) of the NAS release's ScanNet pairs.

    Args:
        root: the folder holding ``new_orders/`` and the split folders.
        split: the split whose pair list and scene folder are read (``"test"``, ``"train"``).
        transform: called on each sample dict.
        normal_decoding: ``"camera"`` or ``"nas"`` (:func:`~nassd.data.normal_files.read_nas_normal`).
        require_normals: make a pair whose reference has no normal file an error (the error
            names how many lack one and where the first one's file was looked for).
    """

    def __init__(self, root: PathLike, split: str = "test",
                 transform: Callable[[dict], dict] | None = None,
                 normal_decoding: str = "camera", require_normals: bool = False):
        if normal_decoding not in NORMAL_DECODINGS:
            raise ValueError(f"normal_decoding must be one of {', '.join(NORMAL_DECODINGS)}, "
                             f"got {normal_decoding!r}")
        self.root, self.split = Path(root), split
        self.transform, self.normal_decoding = transform, normal_decoding
        self.samples: list[tuple[Path, str, str, np.ndarray]] = []
        for scene, reference, source in read_nas_pair_list(nas_pair_list_path(root, split)):
            scene_dir = self.root / split / scene
            poses = [read_scannet_pose(scene_dir / "pose" / f"{f}.txt") for f in (reference, source)]
            if not all(np.isfinite(P).all() for P in poses):
                warnings.warn(f"{scene_dir}: pair {reference} {source} has a non-finite pose; "
                              "skipped", stacklevel=2)
                continue
            self.samples.append((scene_dir, reference, source,
                                 np.linalg.solve(poses[1], poses[0])))
        self.normal_files = [self.normal_path(d, f) for d, f, _, _ in self.samples]
        self.samples_with_normals = sum(p.is_file() for p in self.normal_files)
        missing = [p for p in self.normal_files if not p.is_file()]
        if require_normals and missing:
            raise FileNotFoundError(f"{len(missing)} of {len(self.samples)} samples have no normal "
                                    f"file (the first: {missing[0]}); every sample needs one "
                                    "(--require-normals)")

    def normal_path(self, scene_dir: Path, frame: str) -> Path:
        """``<root>/normals/<split>/<scene>/<frame>_normal.npy``."""
        return self.root / "normals" / self.split / scene_dir.name / f"{frame}_normal.npy"

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        scene_dir, reference, source, src_T_ref = self.samples[index]
        depth = self._depth(scene_dir / "depth", reference)
        size = tuple(depth.shape[-2:])
        K = torch.from_numpy(read_matrix(scene_dir / "intrinsic" / "intrinsic_depth.txt",
                                         (4, 4))[:3, :3])
        normal = None
        if self.normal_files[index].is_file():
            normal = read_nas_normal(self.normal_files[index], K, size, self.normal_decoding)
        elif self.samples_with_normals:
            normal = torch.zeros(3, *size)
        sample = make_sample(load_image(scene_dir / "color" / f"{reference}.jpg", size),
                             load_image(scene_dir / "color" / f"{source}.jpg", size)[None],
                             K, torch.from_numpy(src_T_ref)[None], depth, normal=normal)
        return self.transform(sample) if self.transform is not None else sample

    @staticmethod
    def _depth(folder: Path, frame: str) -> torch.Tensor:
        """(1, H, W) metres from the release's ``.npy`` millimetres (or a 16-bit ``.png``)."""
        npy = folder / f"{frame}.npy"
        millimetres = read_npy(npy, ndim=2) if npy.is_file() else read_png16(folder / f"{frame}.png")
        depth = torch.from_numpy(millimetres.astype(np.float32) / 1000.0)
        return torch.where(torch.isfinite(depth) & (depth > 0), depth, 0.0)[None]
