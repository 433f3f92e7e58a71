"""The sample every dataset yields: a dict of tensors for one reference view and S source views.

Keys (DESIGN.md §2 conventions; all views share one K, the intrinsics at the tensors' resolution):

- ``ref_image``: (3, H, W) float32 RGB in [0, 1]
- ``src_images``: (S, 3, H, W) float32
- ``K``: (3, 3) float32
- ``src_T_ref``: (S, 4, 4) float32, reference-camera to source-camera points
- ``depth``: (1, H, W) float32 z-depth in metres, 0 where unknown
- ``normal``: (3, H, W) float32 unit normals facing the camera, 0 where unknown (optional)
- ``labels``: (1, H, W) uint8 region bit flags, see :data:`LABEL_PLANAR` (optional)

A dataset keeps S fixed so that the default ``torch.utils.data`` collate stacks samples.
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from nassd.data.io import PathLike, read_rgb

LABEL_PLANAR = 1
LABEL_TEXTURELESS = 2


def load_image(path: PathLike, size: tuple[int, int] | None = None) -> torch.Tensor:
    """Read an image as a (3, H, W) float32 tensor in [0, 1], resized to ``size`` = (H, W) if given."""
    image = read_rgb(path)
    if size is not None and image.shape[:2] != tuple(size):
        image = np.array(Image.fromarray(image).resize((size[1], size[0]), Image.BILINEAR))
    return torch.from_numpy(image).permute(2, 0, 1).float().div_(255.0)


def make_sample(ref_image: torch.Tensor, src_images: torch.Tensor, K, src_T_ref, depth,
                normal: torch.Tensor | None = None, labels: torch.Tensor | None = None) -> dict:
    """Assemble a sample dict, casting to the documented dtypes and checking every shape."""
    sample = {
        "ref_image": torch.as_tensor(ref_image, dtype=torch.float32),
        "src_images": torch.as_tensor(src_images, dtype=torch.float32),
        "K": torch.as_tensor(K, dtype=torch.float32),
        "src_T_ref": torch.as_tensor(src_T_ref, dtype=torch.float32),
        "depth": torch.as_tensor(depth, dtype=torch.float32),
    }
    if normal is not None:
        sample["normal"] = torch.as_tensor(normal, dtype=torch.float32)
    if labels is not None:
        sample["labels"] = torch.as_tensor(labels, dtype=torch.uint8)
    check_sample(sample)
    return sample


def check_sample(sample: dict) -> None:
    """Raise ``ValueError`` naming the first key whose shape breaks the layout above."""
    height, width = sample["ref_image"].shape[-2:]
    if sample["src_images"].dim() != 4:
        shape = tuple(sample["src_images"].shape)
        raise ValueError(f"sample['src_images'] must be (S, 3, H, W), got {shape}")
    views = sample["src_images"].shape[0]
    expected = {
        "ref_image": (3, height, width),
        "src_images": (views, 3, height, width),
        "K": (3, 3),
        "src_T_ref": (views, 4, 4),
        "depth": (1, height, width),
        "normal": (3, height, width),
        "labels": (1, height, width),
    }
    for key, shape in expected.items():
        if key in sample and tuple(sample[key].shape) != shape:
            raise ValueError(f"sample[{key!r}] must have shape {shape}, got {tuple(sample[key].shape)}")
