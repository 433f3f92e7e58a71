"""SceneFlow (FlyingThings3D, Monkaa, Driving) final-pass stereo pairs with PFM disparity.

Layout: ``<root>/frames_finalpass/<path>/left/NNNN.png`` with ``.../right/NNNN.png`` beside it
and ``<root>/disparity/<path>/left/NNNN.pfm``. Depth is ``f b / d`` in the dataset's units; the
right view's pose is a pure x translation by the baseline (stereo.py). The focal length is
1050 px, except in Driving's 15 mm scenes (a ``15mm_focallength`` folder), where it is 450 px:
the authors' loader switches on "15mm" in the path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch

from nassd.data.io import PathLike, read_pfm
from nassd.data.sample import load_image
from nassd.data.stereo import stereo_sample


def sceneflow_focal(path: PathLike) -> float:
    """Focal length in pixels of a SceneFlow frame: 450 for a 15 mm lens (Driving's
    ``15mm_focallength``), else 1050 (the 35 mm lens of FlyingThings3D, Monkaa and Driving)."""
    return 450.0 if "15mm" in Path(path).as_posix() else 1050.0


class SceneFlowDataset(torch.utils.data.Dataset):
    """Left-reference, right-source samples (S = 1) of SceneFlow.

    Args:
        root: the folder holding ``frames_finalpass`` and ``disparity``.
        subset: a sub-path to restrict to, e.g. ``"TRAIN"`` or ``"TEST/A"`` ("" for all).
        focal: focal length in pixels for every frame; None (the default) takes it from the
            path: 450 where it contains "15mm", else 1050 (:func:`sceneflow_focal`).
        baseline: stereo baseline (1.0 scene unit in SceneFlow).
        transform: called on each sample dict.

    The principal point is the image centre, ((W - 1) / 2, (H - 1) / 2) (479.5, 269.5 at 960x540).
    """

    samples_with_normals = 0          # no ground-truth normals in this data set

    def __init__(self, root: PathLike, subset: str = "", focal: float | None = None,
                 baseline: float = 1.0, transform: Callable[[dict], dict] | None = None):
        self.root = Path(root)
        frames_dir = self.root / "frames_finalpass" / subset
        if not frames_dir.is_dir():
            raise FileNotFoundError(f"no such folder: {frames_dir}")
        self.lefts = sorted(p for p in frames_dir.rglob("*.png") if p.parent.name == "left")
        if not self.lefts:
            raise ValueError(f"{frames_dir}: no left/*.png frames")
        for left in self.lefts:
            for path in (self.right_path(left), self.disparity_path(left)):
                if not path.is_file():
                    raise FileNotFoundError(f"{left} has no counterpart {path}")
        self.focal, self.baseline, self.transform = focal, baseline, transform

    @staticmethod
    def right_path(left: Path) -> Path:
        return left.parent.parent / "right" / left.name

    def disparity_path(self, left: Path) -> Path:
        relative = left.relative_to(self.root / "frames_finalpass")
        return (self.root / "disparity" / relative).with_suffix(".pfm")

    def __len__(self) -> int:
        return len(self.lefts)

    def __getitem__(self, index: int) -> dict:
        left_path = self.lefts[index]
        left = load_image(left_path)
        height, width = left.shape[-2:]
        disparity_path = self.disparity_path(left_path)
        disparity = read_pfm(disparity_path)
        if disparity.shape != (height, width):
            raise ValueError(f"{disparity_path}: expected a one-channel {(height, width)} "
                             f"disparity, got {disparity.shape}")
        relative = left_path.relative_to(self.root / "frames_finalpass")
        focal = sceneflow_focal(relative) if self.focal is None else self.focal
        K = torch.tensor([[focal, 0.0, (width - 1) / 2],
                          [0.0, focal, (height - 1) / 2],
                          [0.0, 0.0, 1.0]])
        sample = stereo_sample(left, load_image(self.right_path(left_path)),
                               torch.from_numpy(disparity), K, self.baseline)
        return self.transform(sample) if self.transform is not None else sample
