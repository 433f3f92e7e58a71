"""Plots of training logs, benchmark results and studies, on matplotlib (see ``pictures``).

- :func:`metric_over_steps`: a metric (e.g. Abs Rel of ``val_log.csv``) against the step, one line
  per run;
- :func:`memory_vs_resolution`: peak memory and step time of ``bench/bench_train.py`` rows
  (``bench/results/train-*.json``) against the pixels of a step, one line per setting and dtype,
  rows that did not run marked;
- :func:`study_bars`: a metric of ``nassd evaluate`` reports (``metrics.json``) per run and
  region, as grouped bars.

``bench/plot_results.py`` is the command line of these.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from nassd.runtime.logging_utils import read_csv_log
from nassd.pictures.figures import DPI, METRIC_LABELS


def read_json(path: str | Path) -> dict:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not a JSON file ({error})") from None


def _label(key: str) -> str:
    return METRIC_LABELS.get(key, key)


def metric_over_steps(logs: dict[str, str | Path], key: str = "abs_rel") -> Figure:
    """``key`` against the step, one line per ``{label: CSV log path}``."""
    fig = Figure(figsize=(6.4, 4.0), dpi=DPI, layout="constrained")
    ax = fig.subplots()
    for label, path in logs.items():
        rows = read_csv_log(path)
        if not rows or key not in rows[0]:
            raise ValueError(f"{path}: no column {key!r} (columns: "
                             f"{', '.join(rows[0]) if rows else 'none, the log is empty'})")
        ax.plot([r["step"] for r in rows], [r[key] for r in rows], ".-", label=label)
    ax.set_xlabel("training step")
    ax.set_ylabel(_label(key))
    ax.set_title(f"{_label(key)} during training")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def _pixels(row: dict) -> float:
    """Megapixels of one training step: batch x the image's pixels (``size`` = "AxB")."""
    a, b = (int(x) for x in row["size"].split("x"))
    return row["batch"] * a * b / 1e6


def memory_vs_resolution(result: dict) -> Figure:
    """Peak memory (GB) and step time (ms) against megapixels per step, from a train bench file.

    ``result``: ``{"facts": {...}, "rows": [...]}`` with rows of ``setting, size, batch, dtype,
    step_ms, peak_mb, status``; rows whose status is not "ok" are drawn as crosses on the top
    edge and named in the legend.
    """
    rows = result.get("rows")
    if not rows:
        raise ValueError("the benchmark result has no rows")
    fig = Figure(figsize=(11.0, 4.2), dpi=DPI, layout="constrained")
    memory_ax, time_ax = fig.subplots(1, 2)
    series = sorted({(r["setting"], r["dtype"]) for r in rows})
    for (setting, dtype), color in zip(series, _colors(len(series))):
        mine = sorted((r for r in rows if (r["setting"], r["dtype"]) == (setting, dtype)),
                      key=_pixels)
        ok = [r for r in mine if r["status"] == "ok"]
        failed = [r for r in mine if r["status"] != "ok"]
        for ax, field, scale in ((memory_ax, "peak_mb", 1e-3), (time_ax, "step_ms", 1.0)):
            ax.plot([_pixels(r) for r in ok], [r[field] * scale for r in ok], "o-", color=color,
                    label=f"{setting} {dtype}")
            if failed:
                statuses = ", ".join(sorted({r["status"] for r in failed}))
                ax.plot([_pixels(r) for r in failed], [1.0] * len(failed), "x", color=color,
                        markersize=10, transform=ax.get_xaxis_transform(), clip_on=False,
                        label=f"{setting} {dtype}: {statuses}")
    card = result.get("facts", {}).get("card", "unknown card")
    measured = sorted({round(_pixels(r), 3) for r in rows})
    for ax, ylabel in ((memory_ax, "peak GPU memory (GB)"), (time_ax, "training step (ms)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(measured, [f"{p:.3g}" for p in measured], rotation=45, fontsize=8)
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("megapixels per step (batch x image pixels)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
    memory_ax.set_title(f"memory vs resolution ({card})")
    time_ax.set_title(f"step time vs resolution ({card})")
    memory_ax.legend(fontsize=8)
    return fig


def study_bars(reports: dict[str, dict], key: str = "abs_rel",
               dataset: str = "synthetic") -> Figure:
    """``key`` of ``dataset`` per run (``{label: metrics.json}``), one bar per region."""
    regions = []
    for label, report in reports.items():
        groups = report.get("results", {}).get(dataset)
        if groups is None:
            raise ValueError(f"{label}: no results for data set {dataset!r}")
        regions += [g for g in groups if g not in regions and key in groups[g]]
    if not regions:
        raise ValueError(f"no run has the metric {key!r} on {dataset!r}")
    fig = Figure(figsize=(0.45 * len(reports) * len(regions) + 2.5, 4.0), dpi=DPI,
                 layout="constrained")
    ax = fig.subplots()
    width = 0.8 / len(regions)
    x = np.arange(len(reports))
    for i, (region, color) in enumerate(zip(regions, _colors(len(regions)))):
        values = [r["results"][dataset].get(region, {}).get(key, np.nan)
                  for r in reports.values()]
        ax.bar(x + (i - (len(regions) - 1) / 2) * width, values, width, color=color,
               label=region)
    ax.set_xticks(x, list(reports))
    ax.set_ylabel(_label(key))
    ax.set_title(f"{_label(key)} on {dataset}, per run and region")
    ax.grid(alpha=0.3, axis="y")
    ax.legend()
    return fig


def _colors(count: int) -> list:
    return [matplotlib.colormaps["tab10"](i % 10) for i in range(count)]
