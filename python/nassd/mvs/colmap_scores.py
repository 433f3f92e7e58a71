"""The package's depth and normal metrics of the maps in a COLMAP dense workspace.

COLMAP's PatchMatch (run elsewhere: it needs CUDA) and ``nassd reconstruct --colmap-workspace``
write the same files, ``stereo/{depth,normal}_maps/<image>.<type>.bin``, so one function scores
either against the package's samples of the same views, and the two compare on the same
pixels by the same code (:func:`nassd.evaluation.evaluator.score_sample`).

A map is resampled to its sample's grid by nearest neighbour under the area mapping of
``data/resample.py`` (a COLMAP map may be at another resolution than the sample). COLMAP's maps
leave pixels empty (depth 0) where its consistency filter rejected them, so each view is scored
on the pixels that have a depth, and ``coverage`` says what share of the scored ground truth
that is: a filtered map's errors alone would flatter it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import torch

from nassd.mvs.colmap_workspace import INPUT_TYPE, map_path
from nassd.data.colmap_dense import read_depth_map, read_normal_map
from nassd.data.geometry import valid_depth
from nassd.data.resample import _nearest_source
from nassd.evaluation.evaluator import score_sample
from nassd.evaluation.metrics import MetricAggregator


def _to_grid(array: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """A (C, h, w) map on the (height, width) grid by nearest neighbour (area mapping)."""
    rows = _nearest_source(array.shape[-2], height)
    cols = _nearest_source(array.shape[-1], width)
    return array[:, rows[:, None], cols[None, :]]


def score_workspace_maps(workspace: str | Path, samples: Mapping[str, dict],
                         depth_range: tuple[float, float], scale: float = 1.0,
                         input_type: str = INPUT_TYPE) -> dict:
    """Score a workspace's depth (and normal, where present) maps against ground truth.

    Args:
        workspace: a COLMAP dense workspace (``stereo/`` inside).
        samples: image name (as in the model, e.g. ``"000.png"``) -> a sample dict of sample.py
            with ``depth`` (1, H, W) and optionally ``normal`` (3, H, W), of the view the model's
            image shows (same camera, any resolution).
        depth_range: (min, max) ground-truth depths scored, in the samples' units.
        scale: the samples' units per model unit (1 for a metric model).
        input_type: ``"geometric"`` or ``"photometric"`` maps.
    Returns:
        ``{"summary": {group: {metric: value, "images": n}}, "rows": [per image]}``, the
        groups and metrics of ``nassd evaluate``; every row carries its view's ``coverage``,
        the share of its scored ground-truth pixels that the map has a depth for, and the
        ``"all"`` summary the share over all views' pixels.
    """
    if not samples:
        raise ValueError("score_workspace_maps: no samples to score")
    if not scale > 0:
        raise ValueError(f"scale must be a positive number of sample units per model unit, "
                         f"got {scale}")
    aggregator, rows, covered, scored = MetricAggregator(), [], 0, 0
    for name, sample in samples.items():
        height, width = sample["depth"].shape[-2:]
        depth = _to_grid(torch.from_numpy(read_depth_map(
            map_path(workspace, "depth", name, input_type)))[None], height, width) * scale
        normal_file = map_path(workspace, "normal", name, input_type)
        normal = (_to_grid(torch.from_numpy(read_normal_map(normal_file)), height, width)
                  if normal_file.is_file() else None)
        has_depth = valid_depth(depth) & (depth > 0)
        gt = sample["depth"].float()
        in_range = valid_depth(gt) & (gt >= depth_range[0]) & (gt <= depth_range[1])
        coverage = float((has_depth & in_range).sum()) / max(int(in_range.sum()), 1)
        covered, scored = covered + int((has_depth & in_range).sum()), scored + int(in_range.sum())
        masked = dict(sample, depth=torch.where(has_depth, gt, torch.nan))
        for group, (values, angles) in score_sample(depth, normal, masked, depth_range).items():
            aggregator.add(group, values, angles)
            rows.append({"image": name, "region": group, "coverage": coverage, **values})
        if not any(row["image"] == name for row in rows):
            rows.append({"image": name, "region": "all", "coverage": coverage})
    summary = aggregator.summary()
    summary.setdefault("all", {})["coverage"] = covered / max(scored, 1)
    return {"summary": summary, "rows": rows}
