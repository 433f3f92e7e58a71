"""Training augmentation on sample dicts (sample.py): random scale and crop, photometric jitter.

There is no horizontal flip: mirroring the images mirrors the world, so every pose would have to
be conjugated by diag(-1, 1, 1) and every normal's x negated; the matching cost a plane sweep
measures is already equivariant to image translation, and the NAS/DPSNet training recipes do
not flip, so the one exact geometric path (scale + crop with K updated) is all there is.
"""

from __future__ import annotations

import torch

from nassd.data.resample import crop_sample, resize_sample


def scale_and_crop(sample: dict, scale: float, top: int, left: int, size: tuple[int, int]) -> dict:
    """Resize every view by ``scale``, then crop ``size`` = (h, w) at (top, left); K follows.

    The resize and the crop are resample.py's (one convention for images, ground truth and K);
    the resized size is (round(scale H), round(scale W)), and K follows that size exactly.

    Args:
        sample: a sample dict; all views share one K, so all views get the same resize and crop.
        scale: resize factor.
        top, left: crop corner in the resized image. size: crop (h, w).
    Returns:
        A new sample dict; poses are unchanged.
    """
    height, width = sample["ref_image"].shape[-2:]
    new_h, new_w = round(scale * height), round(scale * width)
    return crop_sample(resize_sample(sample, (new_h, new_w)), top, left, size)


class RandomScaleCrop:
    """Random resize by a factor in ``scale_range`` and a random crop of ``size`` = (h, w).

    The factor is raised to the smallest one that fits the crop when the range allows less.
    """

    def __init__(self, size: tuple[int, int], scale_range: tuple[float, float] = (1.0, 1.25),
                 generator: torch.Generator | None = None):
        self.size = size
        self.scale_range = scale_range
        self.generator = generator

    def __call__(self, sample: dict) -> dict:
        height, width = sample["ref_image"].shape[-2:]
        h, w = self.size
        fit = max(h / height, w / width)
        low, high = max(self.scale_range[0], fit), max(self.scale_range[1], fit)
        scale = low + (high - low) * float(torch.rand((), generator=self.generator))
        top = int(torch.randint(round(scale * height) - h + 1, (), generator=self.generator))
        left = int(torch.randint(round(scale * width) - w + 1, (), generator=self.generator))
        return scale_and_crop(sample, scale, top, left, self.size)


class PhotometricJitter:
    """Random contrast and brightness, ``x' = clamp((x - 0.5) c + 0.5 + b, 0, 1)``.

    With ``per_view=False`` (the default) one (c, b) is drawn for the whole sample, keeping the
    views photometrically consistent, as the matching cost assumes; ``per_view=True`` draws one
    per view, to train robustness to exposure changes between views.
    """

    def __init__(self, brightness: float = 0.1, contrast: float = 0.2, per_view: bool = False,
                 generator: torch.Generator | None = None):
        self.brightness = brightness
        self.contrast = contrast
        self.per_view = per_view
        self.generator = generator

    def __call__(self, sample: dict) -> dict:
        images = torch.cat([sample["ref_image"][None], sample["src_images"]])
        draws = images.shape[0] if self.per_view else 1
        shape = (draws, 1, 1, 1)
        c = 1 + self.contrast * (2 * torch.rand(shape, generator=self.generator) - 1)
        b = self.brightness * (2 * torch.rand(shape, generator=self.generator) - 1)
        images = ((images - 0.5) * c + 0.5 + b).clamp(0, 1)
        return {**sample, "ref_image": images[0], "src_images": images[1:]}


class Compose:
    """Apply sample transforms in order."""

    def __init__(self, *transforms):
        self.transforms = transforms

    def __call__(self, sample: dict) -> dict:
        for transform in self.transforms:
            sample = transform(sample)
        return sample
