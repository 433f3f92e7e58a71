"""Evaluation protocols: which pixels each metric scores and how images are combined.

``nassd`` (the default) is the definition of README, "Evaluation protocols"
(:func:`nassd.evaluation.evaluator.score_sample`, :class:`nassd.evaluation.metrics.MetricAggregator`). The others
reproduce the arithmetic of a paper's released code, quirks included, so that numbers can be
set beside that paper's tables; each reports only the metrics its code computes:

- ``nas`` (NAS ``train.py`` / ``train_sflow.py``, ``validate_with_gt``): depth in the sweep
  range ``[mindepth, D * mindepth]``; an image without such a pixel is skipped, normals
  included. Normals: ``acos(|n_pred . n_gt|)`` (``loss_functions.compute_angles``: sign-free,
  the ground truth not renormalised) over every pixel with a non-zero ground-truth normal,
  whatever its depth, averaged per image and then over the images; the normal files decoded as
  NAS's loader does (``normal_decoding="nas"``). SceneFlow: disparity EPE where the ground-truth
  depth ``f b / d*`` lies in ``[5.45 k, 3 * 64 * 5.45 k]``, ``k = f / 1050`` (about
  1-192.7 px), per image, then over images.
- ``dpsnet`` (DPSNet ``test.py``): depth in ``[mindepth, max_depth]`` (10 m unless given); each
  metric's per-image values summed and divided by N + 1 — its error array has
  ``len(loader) / print_freq + 1`` columns, one never written — so every mean is N / (N + 1)
  of the true one.
- ``psmnet`` (PSMNet ``main.py``, ``test``): SceneFlow EPE over pixels with ``d* < 192``,
  pooled over the pixels of each test batch of 8 images (a batch without one counts 0), then
  averaged over the batches.

NAS's decoding expects the release's sign, ``1 - 2 x`` the normal; the files nassd writes
(``nassd synth``, ``prepare-normals``) store ``(1 - n) / 2`` of the camera-facing normal, so
that decoding reads them as ``(n_x, n_y, -|n_z|)``, as NAS's own loader would: the normal
itself except at grazing angles (``n_z > 0``).

KITTI stays uncapped in every protocol: ``nas`` and ``psmnet`` score it by nassd's disparity
rule (every valid pixel, D1 pooled as the devkit does). Angles and means are computed in
float64 (the papers' code runs in float32).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Union

import torch

from nassd.data.geometry import valid_depth
from nassd.data.sceneflow import SceneFlowDataset
from nassd.evaluation.metrics import MetricAggregator, depth_metrics, disparity_metrics

PROTOCOLS = ("nassd", "nas", "dpsnet", "psmnet")

# The eight depth errors of NAS's and DPSNet's loss_functions.compute_errors_test.
PAPER_DEPTH_KEYS = ("abs_rel", "abs_diff", "sq_rel", "rmse", "rmse_log",
                    "delta_1_25", "delta_1_25_2", "delta_1_25_3")
DPSNET_MAX_DEPTH = 10.0                 # DPSNet test.py --maxdepth default
# NAS train_sflow.py on SceneFlow: mindepth 5.45 at f = 1050 px, 64 planes spread over 3 * 64
# disparity levels; depth bounds scaled by k = f / 1050.
NAS_SCENEFLOW_MINDEPTH, NAS_SCENEFLOW_LEVELS, NAS_SCENEFLOW_FOCAL = 5.45, 3 * 64, 1050.0
PSMNET_MAX_DISPARITY = 192.0            # PSMNet main.py test(): mask = disp_true < 192
PSMNET_TEST_BATCH = 8                   # PSMNet main.py TestImgLoader batch_size


@dataclass(frozen=True)
class Protocol:
    """A protocol by name, and whether the data are SceneFlow (where the stereo caps apply)."""

    name: str = "nassd"
    sceneflow: bool = False

    def __post_init__(self):
        check_protocol(self.name)


def check_protocol(name: str) -> str:
    if name not in PROTOCOLS:
        raise ValueError(f"--protocol: expected one of {', '.join(PROTOCOLS)}, got {name!r}")
    return name


def resolve(protocol: Union[str, Protocol], dataset=None) -> Protocol:
    """A :class:`Protocol` from a name; SceneFlow is recognised from ``dataset`` (a
    :class:`~nassd.data.SceneFlowDataset`, possibly wrapped, e.g. in a ResizedDataset)."""
    if isinstance(protocol, Protocol):
        return protocol
    return Protocol(check_protocol(protocol),
                    any(isinstance(d, SceneFlowDataset) for d in _wrapped(dataset)))


def normal_decoding(protocol: Union[str, Protocol]) -> str:
    """How the protocol reads NAS normal files: NAS's loader for ``nas``, else facing the camera."""
    return "nas" if resolve(protocol).name == "nas" else "camera"


def depth_range(protocol: str, mindepth: float, num_planes: int,
                max_depth: Optional[float] = None) -> tuple[float, float]:
    """The ground-truth depths a protocol scores depth at: nassd's sweep range
    ``[mindepth, D * mindepth]`` or with ``max_depth`` ``[mindepth, max_depth]``; NAS's sweep
    range; DPSNet's ``[mindepth, max_depth]`` (10 m by default); psmnet scores no depth."""
    check_protocol(protocol)
    if max_depth is not None and protocol in ("nas", "psmnet"):
        scored = "the sweep range, as NAS's train.py" if protocol == "nas" else "no depth"
        raise ValueError(f"--max-depth: protocol {protocol!r} scores {scored}; leave it out")
    if protocol == "dpsnet" and max_depth is None:
        max_depth = DPSNET_MAX_DEPTH
    if max_depth is None:
        return mindepth, mindepth * num_planes
    if not max_depth > mindepth:
        raise ValueError(f"--max-depth must exceed the model's mindepth {mindepth}, got {max_depth}")
    return mindepth, max_depth


def check_dataset(protocol: Protocol, dataset, stereo: bool) -> None:
    """Refuse data a protocol cannot score as its paper does, naming why."""
    if protocol.name == "psmnet" and not stereo:
        raise ValueError("--protocol psmnet scores rectified stereo disparity only "
                         "(sceneflow, kitti)")
    for d in _wrapped(dataset):
        decoding = getattr(d, "normal_decoding", None)
        if (protocol.name in ("nassd", "nas") and getattr(d, "samples_with_normals", 0)
                and decoding not in (None, normal_decoding(protocol))):
            raise ValueError(f"--protocol {protocol.name} reads normal files with "
                             f"normal_decoding={normal_decoding(protocol)!r}, the data set "
                             f"decodes {decoding!r}: build it with that decoding")


def score(protocol: Protocol, depth: torch.Tensor, normal: Optional[torch.Tensor], sample: dict,
          depth_range: tuple[float, float], stereo: bool) -> Optional[dict]:
    """One image's values under a paper protocol, or None when the protocol skips the image.

    Args as :func:`nassd.evaluation.evaluator.score_sample` (``depth_range`` from the function of that name).
    """
    gt = sample["depth"].float()
    known = valid_depth(gt)
    if stereo and protocol.name in ("nas", "psmnet"):
        # In float64: f b / z once, so the disparity is the file's to within one float32 rounding.
        focal_baseline = float(sample["K"][0, 0]) * float(-sample["src_T_ref"][0, 0, 3])
        pred_d = focal_baseline / depth.double().clamp_min(1e-6)
        gt_d = focal_baseline / gt.double().clamp_min(1e-6)
        if not protocol.sceneflow:                      # KITTI: uncapped, the devkit's rule
            return disparity_metrics(pred_d, gt_d, known)
        if protocol.name == "psmnet":          # pixels without ground truth: none in SceneFlow
            mask = known & (gt_d < PSMNET_MAX_DISPARITY)
            values = {"disparity_pixels": int(mask.sum())}
            if mask.any():
                values["epe"] = float((pred_d - gt_d)[mask].abs().mean())
            return values
        k = float(sample["K"][0, 0]) / NAS_SCENEFLOW_FOCAL
        mask = known & (gt >= NAS_SCENEFLOW_MINDEPTH * k) & (
            gt <= NAS_SCENEFLOW_LEVELS * NAS_SCENEFLOW_MINDEPTH * k)
        if not mask.any():
            return None
        values = {"epe": float((pred_d - gt_d)[mask].abs().mean())}
    else:
        mask = known & (gt >= depth_range[0]) & (gt <= depth_range[1])
        if protocol.name == "psmnet" or not mask.any():
            return None
        values = {k: v for k, v in depth_metrics(depth.float(), gt, mask).items()
                  if k in PAPER_DEPTH_KEYS}
    if protocol.name == "nas" and normal is not None and "normal" in sample:
        angle = nas_normal_mean(normal, sample["normal"])
        if angle is not None:
            values["normal_mean"] = angle
    return values


def nas_normal_mean(pred: torch.Tensor, gt: torch.Tensor) -> Optional[float]:
    """NAS's per-image normal error: the mean of ``acos(|pred . gt|)`` in degrees over the
    pixels whose ground-truth normal is not the zero vector (``(gt != 0).any``), or None."""
    g, p = gt.double(), pred.double()
    mask = (g != 0).any(0)
    if not mask.any():
        return None
    cosine = (g * p).sum(0)[mask].abs().clamp(-1.0, 1.0)
    return float(torch.rad2deg(torch.acos(cosine)).mean())


class PerImageMean:
    """Each key's per-image values summed over the images that have it and divided by their
    number plus ``spare`` (DPSNet's unused column: ``spare=1``)."""

    def __init__(self, spare: int = 0):
        self.spare, self.sums, self.counts, self.images = spare, {}, {}, 0

    def add(self, group: str, values: dict, angles=None) -> None:
        self.images += 1
        for key, value in values.items():
            if math.isfinite(value):
                self.sums[key] = self.sums.get(key, 0.0) + value
                self.counts[key] = self.counts.get(key, 0) + 1

    def summary(self) -> dict:
        if not self.images:
            return {}
        values = {k: s / (self.counts[k] + self.spare) for k, s in self.sums.items()}
        return {"all": {**values, "images": self.images}}


class BatchPooledEPE:
    """PSMNet's test EPE: pooled over the pixels of each run of ``batch`` consecutive images
    (0 for a run without any), then the mean over the runs."""

    def __init__(self, batch: int = PSMNET_TEST_BATCH):
        self.batch, self.errors, self.pixels = batch, [], []

    def add(self, group: str, values: dict, angles=None) -> None:
        pixels = int(values["disparity_pixels"])
        self.pixels.append(pixels)
        self.errors.append(values["epe"] * pixels if pixels else 0.0)

    def summary(self) -> dict:
        if not self.pixels:
            return {}
        runs = range(0, len(self.pixels), self.batch)
        epe = [sum(self.errors[i:i + self.batch]) / max(sum(self.pixels[i:i + self.batch]), 1)
               for i in runs]
        return {"all": {"epe": sum(epe) / len(epe), "disparity_pixels": sum(self.pixels),
                        "images": len(self.pixels)}}


def aggregator(protocol: Protocol, stereo: bool):
    """The aggregator of a protocol's per-image values (MetricAggregator's interface)."""
    if protocol.name == "nassd" or (stereo and not protocol.sceneflow
                                    and protocol.name in ("nas", "psmnet")):
        return MetricAggregator()
    if protocol.name == "psmnet":
        return BatchPooledEPE()
    return PerImageMean(spare=1 if protocol.name == "dpsnet" else 0)


def _wrapped(dataset):
    """``dataset`` and the data sets it wraps (``.base``), outermost first."""
    while dataset is not None:
        yield dataset
        dataset = getattr(dataset, "base", None)
