"""Resizing, cropping and padding of sample dicts (sample.py), K following: the one place where
images, per-pixel ground truth and intrinsics change resolution together.

Resizing maps pixel *areas*: the image of W pixels spans [-0.5, W - 0.5] in DESIGN §2's
integer-centre coordinates, and a resize to W' maps that span onto [-0.5, W' - 0.5], so with
``s = W' / W``::

    u' + 0.5 = s (u + 0.5)        =>   fx' = s fx,   cx' = s (cx + 0.5) - 0.5

(and the same in v with ``H' / H``). This is the mapping of torch's antialiased bilinear filter
(which ignores ``align_corners``), so a large downscale is low-pass filtered without shifting the
picture against K. Per-pixel ground truth (depth, normals, labels) is resampled by nearest
neighbour under the same mapping — output pixel u' reads input pixel ``floor((u' + 0.5) / s)``
— so no depth is invented across an edge.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

PER_PIXEL = ("depth", "normal", "labels")


def resize_sample(sample: dict, size: tuple[int, int]) -> dict:
    """Resize every view of a sample to ``size`` = (H', W'), K following (module docstring).

    Images are resampled bilinearly with antialiasing, per-pixel ground truth by nearest
    neighbour; poses are unchanged. A sample already of that size is returned as is.
    """
    height, width = sample["ref_image"].shape[-2:]
    new_h, new_w = (int(s) for s in size)
    if new_h < 1 or new_w < 1:
        raise ValueError(f"resize size must be positive (H, W), got {tuple(size)}")
    if (height, width) == (new_h, new_w):
        return sample
    out = dict(sample)
    images = torch.cat([sample["ref_image"][None], sample["src_images"]])
    images = F.interpolate(images, size=(new_h, new_w), mode="bilinear", align_corners=False,
                           antialias=True).clamp(0, 1)
    out["ref_image"], out["src_images"] = images[0], images[1:]
    rows, cols = _nearest_source(height, new_h), _nearest_source(width, new_w)
    for key in PER_PIXEL:
        if key in sample:
            out[key] = sample[key][:, rows[:, None], cols[None, :]]
    sy, sx = new_h / height, new_w / width
    K = sample["K"].clone()
    K[0] *= sx
    K[1] *= sy
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    out["K"] = K
    return out


def crop_sample(sample: dict, top: int, left: int, size: tuple[int, int]) -> dict:
    """Cut the (h, w) = ``size`` window at (top, left) out of every view: ``cx -= left``,
    ``cy -= top``."""
    height, width = sample["ref_image"].shape[-2:]
    h, w = size
    if not (0 <= top <= height - h and 0 <= left <= width - w):
        raise ValueError(f"crop {tuple(size)} at ({top}, {left}) does not fit the "
                         f"{(height, width)} image")
    out = dict(sample)
    window = (..., slice(top, top + h), slice(left, left + w))
    for key in ("ref_image", "src_images", *PER_PIXEL):
        if key in sample:
            out[key] = sample[key][window]
    K = sample["K"].clone()
    K[0, 2] -= left
    K[1, 2] -= top
    out["K"] = K
    return out


def pad_sample(sample: dict, size: tuple[int, int]) -> dict:
    """Extend every view at the bottom and right to ``size`` = (H', W') >= (H, W).

    K is unchanged (the origin stays at the top-left pixel). Images repeat their edge pixels,
    so the network sees no artificial border; the added ground-truth pixels have no value
    (depth 0, normal 0, labels 0), so metrics over the padded sample are those of the original
    pixel grid.
    """
    height, width = sample["ref_image"].shape[-2:]
    new_h, new_w = size
    if new_h < height or new_w < width:
        raise ValueError(f"pad size {tuple(size)} is smaller than the {(height, width)} image")
    if (height, width) == (new_h, new_w):
        return sample
    amount = (0, new_w - width, 0, new_h - height)
    out = dict(sample)
    images = torch.cat([sample["ref_image"][None], sample["src_images"]])
    images = F.pad(images, amount, mode="replicate")
    out["ref_image"], out["src_images"] = images[0], images[1:]
    for key in PER_PIXEL:
        if key in sample:
            out[key] = F.pad(sample[key], amount, value=0)
    return out


def _nearest_source(size: int, new_size: int) -> torch.Tensor:
    """Input index read by each of ``new_size`` output pixels: floor((i' + 0.5) size / new_size)."""
    index = ((torch.arange(new_size, dtype=torch.float64) + 0.5) * (size / new_size)).floor()
    return index.long().clamp_(0, size - 1)
