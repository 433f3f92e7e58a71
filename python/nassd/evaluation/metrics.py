"""Evaluation metrics of depth, normals and rectified-stereo disparity, as the papers report them.

Depth (DeMoN / DPSNet / NAS tables), over the valid ground-truth pixels of one image, with
``z`` the prediction and ``z*`` the ground truth:

- ``abs_rel``   mean |z - z*| / z*
- ``abs_diff``  mean |z - z*|                                  (metres)
- ``abs_inv``   mean |1/z - 1/z*|   (DeMoN's L1-inv, "Abs R-Inv"; 1/metres)
- ``sq_rel``    mean (z - z*)^2 / z*
- ``rmse``      sqrt(mean (z - z*)^2)
- ``rmse_log``  sqrt(mean (log z - log z*)^2)
- ``sc_inv``    scale-invariant log error, sqrt(mean d^2 - (mean d)^2), d = log z - log z*
- ``delta_1_25``, ``delta_1_25_2``, ``delta_1_25_3``: fraction of pixels with
  max(z/z*, z*/z) < 1.25, 1.25^2, 1.25^3

Normals: the angle between predicted and ground-truth normals in degrees; ``mean``, ``median``
and the percentage of pixels under 11.25, 22.5 and 30 degrees.

Disparity (SceneFlow, KITTI 2015), with ``d = f b / z``: ``epe`` the mean absolute error in
pixels, ``bad1_pct`` / ``bad3_pct`` the percentage of pixels off by more than 1 / 3 px, and
``d1_pct`` KITTI's D1: outliers off by more than 3 px *and* more than 5% of the true disparity;
``disparity_pixels`` the number of pixels scored.

Aggregation over a data set follows each benchmark:

- depth: the mean of the per-image values (DPSNet's ``test.py``);
- ``epe``, ``bad1_pct``, ``bad3_pct``: the mean of the per-image values (the SceneFlow
  protocol of the stereo papers, one image per batch);
- ``d1_pct``: pooled over the pixels of all images, as the KITTI 2015 devkit does — the
  outliers of all images divided once by their valid pixels (:data:`POOLED_KEYS`);
  ``disparity_pixels`` is summed;
- normals: all pixels of all images pooled (the surface-normal protocol), with the median
  taken from a histogram of 0.01-degree bins.
"""

from __future__ import annotations

import math
from collections import defaultdict

import torch

DEPTH_KEYS = ("abs_rel", "abs_diff", "abs_inv", "sq_rel", "rmse", "rmse_log", "sc_inv",
              "delta_1_25", "delta_1_25_2", "delta_1_25_3")
NORMAL_KEYS = ("normal_mean", "normal_median", "normal_pct_11_25", "normal_pct_22_5",
               "normal_pct_30")
DISPARITY_KEYS = ("epe", "bad1_pct", "bad3_pct", "d1_pct")
# Keys pooled over pixels: each image's value weighted by its count under the named key.
POOLED_KEYS = {"d1_pct": "disparity_pixels"}
# Counts summed over the images.
SUMMED_KEYS = ("disparity_pixels",)
NORMAL_THRESHOLDS = (11.25, 22.5, 30.0)

# Predictions are clamped to this before logs and inverses, so a zero depth gives a large but
# finite error instead of inf/NaN that would poison a data-set mean.
_MIN_DEPTH = 1e-6


def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> dict[str, float]:
    """The depth metrics of one image over ``mask``.

    Args:
        pred, gt: depth maps of the same shape (any), metres.
        mask: bool, same shape, the pixels to score (ground truth valid).
    Returns:
        ``{key: value}`` for :data:`DEPTH_KEYS`, or an empty dict when ``mask`` selects nothing.
    """
    _check_same_shape(pred=pred, gt=gt, mask=mask)
    z = pred[mask].double().clamp_min(_MIN_DEPTH)
    t = gt[mask].double()
    if t.numel() == 0:
        return {}
    diff = z - t
    log_diff = z.log() - t.log()
    ratio = torch.maximum(z / t, t / z)
    return {
        "abs_rel": float((diff.abs() / t).mean()),
        "abs_diff": float(diff.abs().mean()),
        "abs_inv": float((1 / z - 1 / t).abs().mean()),
        "sq_rel": float((diff ** 2 / t).mean()),
        "rmse": float(diff.pow(2).mean().sqrt()),
        "rmse_log": float(log_diff.pow(2).mean().sqrt()),
        "sc_inv": float((log_diff.pow(2).mean() - log_diff.mean() ** 2).clamp_min(0).sqrt()),
        "delta_1_25": float((ratio < 1.25).double().mean()),
        "delta_1_25_2": float((ratio < 1.25 ** 2).double().mean()),
        "delta_1_25_3": float((ratio < 1.25 ** 3).double().mean()),
    }


def normal_angles(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Angles in degrees between (3, ...) normal maps at the pixels of ``mask`` (shape ...).

    Pixels where either normal is the zero vector or non-finite are left out (no ground truth).
    Neither map needs to be unit length.
    """
    if pred.shape != gt.shape or pred.shape[0] != 3:
        raise ValueError(f"pred and gt must be (3, ...) normal maps of one shape, got "
                         f"{tuple(pred.shape)} and {tuple(gt.shape)}")
    _check_same_shape(gt=gt[0], mask=mask)
    p, g = pred.double(), gt.double()
    norms = p.norm(dim=0) * g.norm(dim=0)
    valid = mask & (norms > 0) & torch.isfinite(norms)
    cosine = (p * g).sum(0)[valid] / norms[valid]
    return torch.rad2deg(torch.acos(cosine.clamp(-1.0, 1.0)))


def normal_metrics(angles: torch.Tensor) -> dict[str, float]:
    """Mean, median and % under the thresholds of a 1-D tensor of angles (degrees)."""
    if angles.numel() == 0:
        return {}
    angles = angles.double()
    out = {"normal_mean": float(angles.mean()), "normal_median": float(angles.quantile(0.5))}
    for threshold, key in zip(NORMAL_THRESHOLDS, NORMAL_KEYS[2:]):
        out[key] = 100.0 * float((angles < threshold).double().mean())
    return out


def disparity_metrics(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> dict[str, float]:
    """EPE, >1 px and >3 px error rates, KITTI D1 and the pixel count of one disparity map
    over ``mask``."""
    _check_same_shape(pred=pred, gt=gt, mask=mask)
    d, t = pred[mask].double(), gt[mask].double()
    if t.numel() == 0:
        return {}
    error = (d - t).abs()
    return {
        "epe": float(error.mean()),
        "bad1_pct": 100.0 * float((error > 1).double().mean()),
        "bad3_pct": 100.0 * float((error > 3).double().mean()),
        "d1_pct": 100.0 * float(((error > 3) & (error > 0.05 * t.abs())).double().mean()),
        "disparity_pixels": t.numel(),
    }


class AngleHistogram:
    """Pools normal angles over many images without keeping them: exact mean and threshold
    counts, and the median to within one bin (0.01 degree) from a histogram."""

    BIN = 0.01

    def __init__(self):
        self.bins = torch.zeros(int(round(180 / self.BIN)) + 1, dtype=torch.float64)
        self.count = 0
        self.total = 0.0
        self.below = [0] * len(NORMAL_THRESHOLDS)

    def add(self, angles: torch.Tensor) -> None:
        angles = angles.double().flatten()
        if angles.numel() == 0:
            return
        index = (angles / self.BIN).floor().long().clamp(0, self.bins.numel() - 1)
        self.bins += torch.bincount(index, minlength=self.bins.numel()).double()
        self.count += angles.numel()
        self.total += float(angles.sum())
        for i, threshold in enumerate(NORMAL_THRESHOLDS):
            self.below[i] += int((angles < threshold).sum())

    def summary(self) -> dict[str, float]:
        if self.count == 0:
            return {}
        cumulative = self.bins.cumsum(0)
        median_bin = int(torch.searchsorted(cumulative, torch.tensor(self.count / 2.0,
                                                                     dtype=torch.float64)))
        out = {"normal_mean": self.total / self.count,
               "normal_median": (median_bin + 0.5) * self.BIN}
        for key, below in zip(NORMAL_KEYS[2:], self.below):
            out[key] = 100.0 * below / self.count
        return out


class MetricAggregator:
    """Collects per-image metric dicts by group ("all", "planar", ...) and summarises them.

    Depth and disparity keys are averaged over the images that had a value, except the
    :data:`POOLED_KEYS` (weighted by their pixel counts) and the :data:`SUMMED_KEYS`; normal
    keys come from the pooled :class:`AngleHistogram` of the group.
    """

    def __init__(self):
        self.sums: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.weights: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.images: dict[str, int] = defaultdict(int)
        self.angles: dict[str, AngleHistogram] = defaultdict(AngleHistogram)

    def add(self, group: str, values: dict[str, float], angles: torch.Tensor | None = None) -> None:
        self.images[group] += 1
        for key, value in values.items():
            if key in NORMAL_KEYS or not math.isfinite(value):
                continue
            weight = float(values[POOLED_KEYS[key]]) if key in POOLED_KEYS else 1.0
            self.sums[group][key] += value * weight
            self.weights[group][key] += weight
        if angles is not None:
            self.angles[group].add(angles)

    def summary(self) -> dict[str, dict[str, float]]:
        """``{group: {key: value, "images": n}}`` in insertion order of the groups."""
        out = {}
        for group in self.images:
            values = {key: total if key in SUMMED_KEYS else total / self.weights[group][key]
                      for key, total in self.sums[group].items() if self.weights[group][key] > 0}
            values.update(self.angles[group].summary() if group in self.angles else {})
            values["images"] = self.images[group]
            out[group] = values
        return out


def _check_same_shape(**tensors: torch.Tensor) -> None:
    shapes = {name: tuple(t.shape) for name, t in tensors.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"shapes differ: {shapes}")
