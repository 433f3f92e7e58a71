"""Evaluation: the paper's depth, normal and disparity metrics of a model on data sets.

Which pixels each metric scores, per image:

- depth (and normals): by default where the ground truth lies in the model's sweep range
  ``[mindepth, D * mindepth]`` — the depths the planes can represent, the mask the losses
  train on, not a benchmark's protocol. ``--max-depth M`` scores DPSNet's protocol instead
  (its ``test.py``): ``mindepth <= z* <= M``, M = 10 m by default. Normals are scored where,
  besides, the ground truth has a normal.
- disparity ``f b / z`` (rectified stereo: SceneFlow, KITTI): every pixel with valid ground
  truth, whatever its depth, as the SceneFlow papers and the KITTI devkit score.

Data sets are predicted at their native resolution, padded to multiples of 4
(:class:`~nassd.data.datasets.ResizedDataset`), so the scores are those of the original pixel grid
(KITTI's benchmark protocol); ``--size`` resizes instead and scores the resized grid.
Aggregation over images: :mod:`nassd.evaluation.metrics`. Where a sample has region labels, every
metric is also computed on its planar and its textureless pixels. ``--protocol nas|dpsnet|psmnet``
scores by the rules of a paper's released code instead (:mod:`nassd.evaluation.protocols`).
Results: a printed table, ``metrics.json`` (per data set and region) and ``per_image.csv``.
With ``--pictures N``, ``pictures/<data set>_NNN.png``: each of the first N images' depth,
error and normal maps.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import torch
from tqdm import tqdm

from nassd.data import LABEL_PLANAR, LABEL_TEXTURELESS
from nassd.data.geometry import valid_depth
from nassd.evaluation import protocols
from nassd.evaluation.metrics import (DEPTH_KEYS, DISPARITY_KEYS, NORMAL_KEYS, depth_metrics,
                                      disparity_metrics, normal_angles, normal_metrics)
from nassd.models.inference import run_model, to_device

REGIONS = {"planar": LABEL_PLANAR, "textureless": LABEL_TEXTURELESS}


@dataclass
class EvalReport:
    """``summary[group][key]`` (group: "all", "planar", "textureless") and per-image rows."""

    summary: dict = field(default_factory=dict)
    rows: list = field(default_factory=list)
    seconds: float = 0.0


def score_sample(depth: torch.Tensor, normal: Optional[torch.Tensor], sample: dict,
                 depth_range: tuple[float, float], stereo: bool = False,
                 protocol: str | protocols.Protocol = "nassd") -> dict:
    """Per-group metrics of one image: ``{group: (values, angles or None)}``.

    Args:
        depth: (1, H, W) prediction. normal: (3, H, W) prediction or None.
        sample: the (un-batched) sample with ``depth`` and optionally ``normal``, ``labels``.
        depth_range: (min, max) ground-truth depths at which depth and normals are scored.
        stereo: also score disparity (S = 1 rectified pair; baseline from ``src_T_ref``), at
            every pixel with valid ground truth.
        protocol: ``"nassd"`` (the rules above) or a paper's (:mod:`nassd.evaluation.protocols`), which
            scores the "all" group only.
    """
    protocol = protocols.resolve(protocol)
    if protocol.name != "nassd":
        values = protocols.score(protocol, depth, normal, sample, depth_range, stereo)
        return {} if values is None else {"all": (values, None)}
    gt = sample["depth"].float()
    known = valid_depth(gt)
    in_range = known & (gt >= depth_range[0]) & (gt <= depth_range[1])
    regions = {"all": torch.ones_like(known)}
    if "labels" in sample:
        for name, bit in REGIONS.items():
            regions[name] = (sample["labels"] & bit) > 0
    out = {}
    for group, region in regions.items():
        mask, disparity_mask = in_range & region, known & region
        if not bool(mask.any() or (stereo and disparity_mask.any())):
            continue
        values = depth_metrics(depth.float(), gt, mask)
        angles = None
        if normal is not None and "normal" in sample:
            angles = normal_angles(normal.float(), sample["normal"].float(), mask[0])
            values.update(normal_metrics(angles))
        if stereo:
            focal_baseline = float(sample["K"][0, 0]) * float(-sample["src_T_ref"][0, 0, 3])
            values.update(disparity_metrics(focal_baseline / depth.float().clamp_min(1e-6),
                                            focal_baseline / gt.clamp_min(1e-6), disparity_mask))
        out[group] = (values, angles)
    return out


def evaluate_model(model, dataset, device: torch.device, depth_range: tuple[float, float],
                   stereo: bool = False, amp: str = "none", max_samples: Optional[int] = None,
                   progress: bool = True, desc: str = "evaluate", on_prediction=None,
                   batch_size: int = 1,
                   protocol: str | protocols.Protocol = "nassd") -> EvalReport:
    """Score ``model`` (put in eval mode, on ``device``) on the samples of ``dataset``.

    ``batch_size`` > 1 needs samples of one size (e.g. a :class:`~nassd.data.datasets.ResizedDataset`
    with a fixed size); eval-mode BatchNorm makes the scores independent of it, and on a CPU a
    batch is much faster per image than single images.
    ``on_prediction(i, sample, output)`` is called per image (e.g. to write pictures), with the
    output sliced to that image (batch of one).
    ``protocol``: which pixels are scored and how images are combined (:mod:`nassd.evaluation.protocols`;
    ``depth_range`` from :func:`nassd.evaluation.protocols.depth_range`).
    """
    count = len(dataset) if max_samples is None else min(max_samples, len(dataset))
    if count == 0:
        raise ValueError(f"{desc}: the data set has no samples")
    protocol = protocols.resolve(protocol, dataset)
    protocols.check_dataset(protocol, dataset, stereo)
    model.eval()
    aggregator = protocols.aggregator(protocol, stereo)
    report = EvalReport()
    start = time.perf_counter()
    with tqdm(total=count, desc=desc, unit="img", disable=not progress, leave=False) as bar:
        for first in range(0, count, batch_size):
            indices = range(first, min(first + batch_size, count))
            samples = [dataset[i] for i in indices]
            batch = to_device(torch.utils.data.default_collate(
                [{k: v for k, v in s.items() if isinstance(v, torch.Tensor)} for s in samples]),
                device)
            output = run_model(model, batch, amp)
            for j, (i, sample) in enumerate(zip(indices, samples)):
                one = dataclasses.replace(output, **{
                    f.name: getattr(output, f.name)[j:j + 1] for f in dataclasses.fields(output)
                    if getattr(output, f.name) is not None})
                depth = one.final_depth[0].float().cpu()
                normal = one.final_normal[0].float().cpu() if one.final_normal is not None else None
                for group, (values, angles) in score_sample(depth, normal, sample, depth_range,
                                                            stereo, protocol).items():
                    aggregator.add(group, values, angles)
                    report.rows.append({"image": i, "region": group, **values})
                if on_prediction is not None:
                    on_prediction(i, sample, one)
            bar.update(len(indices))
    report.summary = aggregator.summary()
    report.seconds = time.perf_counter() - start
    return report


def picture_writer(out_dir: Path, name: str, limit: int, fmt: str = "png", caption=None):
    """An ``on_prediction`` callback writing the first ``limit`` images' prediction figures,
    image ``i``'s titled ``caption(i)`` when given (its model and sample: figure_caption)."""
    # matplotlib loads with the first writer, not with the CLI (figure_options.py)
    from nassd.pictures.figures import prediction_figure, save_figure

    def draw(i: int, sample: dict, output) -> None:
        if i < limit:
            save_figure(prediction_figure(sample, output, caption=caption and caption(i)),
                        out_dir / f"{name}_{i:03d}", fmt)

    return draw


def format_table(results: dict[str, dict], keys: tuple[str, ...], title: str) -> str:
    """A text table of ``results[name][key]`` (name: "dataset/region" or a model name)."""
    present = [k for k in keys if any(k in v for v in results.values())]
    if not present:
        return ""
    name_w = max(12, *(len(n) for n in results))
    header = f"{title:<{name_w}}" + "".join(f"{_short(k):>11}" for k in present)
    lines = [header, "-" * len(header)]
    for name, values in results.items():
        cells = "".join(f"{values[k]:>11.4f}" if k in values else f"{'-':>11}" for k in present)
        lines.append(f"{name:<{name_w}}{cells}")
    return "\n".join(lines)


def format_report(results: dict[str, dict]) -> str:
    """Depth, normal and disparity tables of flat ``{name: {key: value}}`` results."""
    tables = [format_table(results, DEPTH_KEYS, "depth"),
              format_table(results, NORMAL_KEYS, "normals (deg, %)"),
              format_table(results, DISPARITY_KEYS, "disparity (px, %)")]
    return "\n\n".join(t for t in tables if t)


def flatten(summaries: dict[str, dict]) -> dict[str, dict]:
    """``{dataset: {group: values}}`` -> ``{"dataset/group": values}`` ("all" kept short)."""
    return {(d if g == "all" else f"{d}/{g}"): v
            for d, s in summaries.items() for g, v in s.items()}


def write_report(out_dir: Path, summaries: dict[str, dict], rows: dict[str, list],
                 extra: Optional[dict] = None) -> tuple[Path, Path]:
    """``metrics.json`` (summaries + extra) and ``per_image.csv`` (rows of every data set)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "metrics.json"
    json_path.write_text(json.dumps({**(extra or {}), "results": summaries}, indent=2))
    csv_path = out_dir / "per_image.csv"
    all_rows = [{"dataset": name, **row} for name, dataset_rows in rows.items()
                for row in dataset_rows]
    columns = list(dict.fromkeys(k for row in all_rows for k in row))
    with open(csv_path, "w", newline="") as file:
        writer = csv.DictWriter(file, columns)
        writer.writeheader()
        writer.writerows(all_rows)
    return json_path, csv_path


def _short(key: str) -> str:
    return (key.replace("delta_1_25", "d<1.25").replace("normal_", "n_").replace("_pct", "%"))


def depth_protocol(mindepth: float, num_planes: int,
                   max_depth: Optional[float] = None) -> tuple[float, float]:
    """The ground-truth depths scored: the sweep range ``[mindepth, D * mindepth]``, or with
    ``max_depth`` DPSNet's ``[mindepth, max_depth]``."""
    return protocols.depth_range("nassd", mindepth, num_planes, max_depth)
