"""KITTI 2015 stereo: left (image_2) reference, right (image_3) source, sparse disparity ground truth.

Layout under ``root`` (e.g. ``data_scene_flow/training``)::

    image_2/NNNNNN_10.png, image_3/NNNNNN_10.png      rectified pair
    disp_occ_0/NNNNNN_10.png                          uint16 disparity * 256, 0 = no value
    calib_cam_to_cam/NNNNNN.txt                       calibration (from data_scene_flow_calib)

K is ``P_rect_02[:, :3]``; the baseline is the x distance between the rectified cameras 2 and 3,
from their translations ``t = K^-1 P[:, 3]``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from nassd.data.io import PathLike, read_png16
from nassd.data.sample import load_image
from nassd.data.stereo import stereo_sample


def read_kitti_calibration(path: PathLike) -> tuple[np.ndarray, float]:
    """K (3, 3) and baseline (metres) from a KITTI ``calib_cam_to_cam`` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    entries = {}
    for line in path.read_text().splitlines():
        key, sep, values = line.partition(":")
        if sep and key.strip() in ("P_rect_02", "P_rect_03"):
            try:
                entries[key.strip()] = np.array([float(x) for x in values.split()]).reshape(3, 4)
            except ValueError as error:
                raise ValueError(f"{path}: bad {key.strip()} ({error})") from error
    missing = {"P_rect_02", "P_rect_03"} - entries.keys()
    if missing:
        raise ValueError(f"{path}: missing {', '.join(sorted(missing))}")
    P2, P3 = entries["P_rect_02"], entries["P_rect_03"]
    K = P2[:, :3]
    if not np.allclose(P3[:, :3], K, rtol=1e-6, atol=1e-6):
        raise ValueError(f"{path}: P_rect_02 and P_rect_03 have different intrinsics")
    t2, t3 = np.linalg.solve(K, P2[:, 3]), np.linalg.solve(K, P3[:, 3])
    baseline = float(t2[0] - t3[0])
    if not np.isfinite(baseline) or baseline <= 0:
        raise ValueError(f"{path}: camera 3 is not to the right of camera 2 (baseline {baseline})")
    return K, baseline


class Kitti2015Dataset(torch.utils.data.Dataset):
    """Samples (S = 1) of the KITTI 2015 training pairs; depth is ``f b / d``, 0 where no disparity.

    Args:
        root: the folder holding ``image_2``, ``image_3``, ``disp_occ_0``, ``calib_cam_to_cam``.
        transform: called on each sample dict.
    """

    samples_with_normals = 0          # no ground-truth normals in this data set

    def __init__(self, root: PathLike, transform: Callable[[dict], dict] | None = None):
        self.root = Path(root)
        image_dir = self.root / "image_2"
        if not image_dir.is_dir():
            raise FileNotFoundError(f"no such folder: {image_dir}")
        self.names = sorted(p.name for p in image_dir.glob("*_10.png"))
        if not self.names:
            raise ValueError(f"{image_dir}: no NNNNNN_10.png frames")
        self.transform = transform

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> dict:
        name = self.names[index]
        K, baseline = read_kitti_calibration(
            self.root / "calib_cam_to_cam" / f"{name.split('_')[0]}.txt")
        left = load_image(self.root / "image_2" / name)
        right = load_image(self.root / "image_3" / name)
        disparity_path = self.root / "disp_occ_0" / name
        disparity = read_png16(disparity_path).astype(np.float32) / 256.0
        for path, shape in ((self.root / "image_3" / name, right.shape[-2:]),
                            (disparity_path, disparity.shape)):
            if tuple(shape) != tuple(left.shape[-2:]):
                raise ValueError(f"{path}: size {tuple(shape)} differs from image_2's "
                                 f"{tuple(left.shape[-2:])}")
        sample = stereo_sample(left, right, torch.from_numpy(disparity), torch.from_numpy(K),
                               baseline)
        return self.transform(sample) if self.transform is not None else sample
