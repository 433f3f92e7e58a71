"""Normal maps on disk in the format of the NAS release.

NAS stores ``new_normals/<scene>/<NNNN>_normal.npy``: a (H, W, 3) float16 array ``x`` whose
normal is ``1 - 2 x`` (the release's loader decodes so), with no promise about the sign of n. The release extracts ``new_normals/``
beside the split folders ``train/`` and ``test/`` (its loader reads ``./dataset/new_normals/``
for scenes under ``./dataset/train/``); ``nassd synth`` writes it inside the data set root.
Readers look in both places (:func:`nas_normal_dirs`). Decoding maps it to
DESIGN.md §2: ``n = 2 x - 1``, renormalised, and negated where ``n · ray > 0`` (ray = K^-1 (u, v, 1)
is the viewing ray) so that every normal faces the camera. Entries whose decoded length is far
from 1 (e.g. a stored 0, which decodes to (-1, -1, -1)) and the encoding of a zero normal
(0.5, 0.5, 0.5) both decode to 0, "no normal".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from nassd.data.geometry import pixel_grid
from nassd.data.io import PathLike, read_npy

NORMAL_DECODINGS = ("camera", "nas")


def nas_normal_path(scene_dir: PathLike, frame: str) -> Path:
    """``<root>/new_normals/<scene>/<frame>_normal.npy`` for ``scene_dir = <root>/<scene>``:
    where ``nassd synth`` writes a frame's normals (inside the data set root)."""
    scene_dir = Path(scene_dir)
    return scene_dir.parent / "new_normals" / scene_dir.name / f"{frame}_normal.npy"


def nas_normal_dirs(scene_dir: PathLike) -> tuple[Path, Path]:
    """The folders that may hold the normals of ``scene_dir = <split>/<scene>``, in search
    order: ``<split>/../new_normals/<scene>`` (the NAS release, beside ``train/`` and
    ``test/``) and ``<split>/new_normals/<scene>`` (:func:`nas_normal_path`)."""
    scene_dir = Path(scene_dir)
    return (scene_dir.parent.parent / "new_normals" / scene_dir.name,
            scene_dir.parent / "new_normals" / scene_dir.name)


def find_nas_normal(scene_dir: PathLike, frame: str) -> Path | None:
    """The first existing ``<frame>_normal.npy`` of :func:`nas_normal_dirs`, or None."""
    for folder in nas_normal_dirs(scene_dir):
        path = folder / f"{frame}_normal.npy"
        if path.is_file():
            return path
    return None


def write_nas_normal(path: PathLike, normal: torch.Tensor) -> None:
    """Write a (3, H, W) normal map (zeros for "no normal") as NAS's (H, W, 3) float16
    ``(1 - n) / 2``: the release loader's ``1 - 2 x`` gives n back (``decoding="nas"``), and the
    camera-facing decoding, blind to the sign, gives n too."""
    if normal.dim() != 3 or normal.shape[0] != 3:
        raise ValueError(f"{path}: normal must be (3, H, W), got {tuple(normal.shape)}")
    encoded = ((1.0 - normal.permute(1, 2, 0).cpu().numpy()) / 2.0).astype(np.float16)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.save(path, encoded)


def read_nas_normal(path: PathLike, K: torch.Tensor, size: tuple[int, int],
                    decoding: str = "camera") -> torch.Tensor:
    """Read a NAS normal file as a (3, H, W) float32 map facing the camera, 0 where unknown.

    Args:
        path: the ``_normal.npy`` file.
        K: (3, 3) intrinsics of the view (for the viewing rays).
        size: the expected (H, W); a file of another shape is an error.
        decoding: ``"camera"`` (the default, above) or ``"nas"``, the release loader's
            ``1 - 2 x`` with ``n_z = -|n_z|`` (module docstring).
    """
    if decoding not in NORMAL_DECODINGS:
        raise ValueError(f"normal decoding must be one of {', '.join(NORMAL_DECODINGS)}, "
                         f"got {decoding!r}")
    encoded = read_npy(path, ndim=3)
    if encoded.shape != (*size, 3):
        raise ValueError(f"{path}: expected a normal map of shape {(*size, 3)}, got {encoded.shape}")
    if decoding == "nas":
        return _nas_decoding(encoded)
    normal = torch.from_numpy(encoded.astype(np.float32)).permute(2, 0, 1) * 2.0 - 1.0
    length = normal.norm(dim=0, keepdim=True)
    known = torch.isfinite(length) & ((length - 1.0).abs() < 0.1)
    normal = torch.where(known, normal / length.clamp(min=1e-6), torch.zeros_like(normal))
    rays = torch.linalg.solve(K.float(), pixel_grid(*size).reshape(3, -1)).reshape(3, *size)
    return torch.where((normal * rays).sum(0, keepdim=True) > 0, -normal, normal)


def _nas_decoding(encoded: np.ndarray) -> torch.Tensor:
    """NAS data_loader.py: ``gt = 1 - 2 x``, then ``gt[..., 2] = -|gt[..., 2]|``, as (3, H, W)."""
    normal = 1.0 - 2.0 * torch.from_numpy(encoded.astype(np.float32)).permute(2, 0, 1)
    normal[2] = -normal[2].abs()
    return torch.where(torch.isfinite(normal).all(0, keepdim=True), normal, 0.0)
