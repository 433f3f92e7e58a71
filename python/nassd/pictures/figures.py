"""Figures of images, depth, error, probability and normal maps, on matplotlib.

Figures are :class:`matplotlib.figure.Figure` objects (no pyplot: no display, no GUI backend,
no global state); PNG is rendered by Agg. Every map panel is the same size in inches whatever the
model's input size, its pixels upscaled nearest-neighbour, and carries a colour bar with its
unit and colour-map name; normal maps carry a legend sphere instead. Pixels without a value
(non-finite, or outside a mask) are drawn in ``MASKED`` grey, which is on none of the maps. A
figure's title says which model and sample it shows where the caller knows
(:func:`~nassd.pictures.figure_options.figure_caption`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import matplotlib
import numpy as np
import torch
from matplotlib.colors import FuncNorm, Normalize
from matplotlib.figure import Figure

from nassd.pictures.figure_options import FORMATS

DEPTH_CMAP = "turbo_r"       # near = red, far = blue
ERROR_CMAP = "magma"
PROBABILITY_CMAP = "viridis"
MASKED = (0.72, 0.72, 0.72)  # saturated maps have no grey; unit normals never give one (|2c-1|<1)
DPI = 100
PANEL_INCHES = 3.0           # width of one map panel; 300 px at DPI


def to_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _masked(values, mask=None) -> np.ma.MaskedArray:
    """(H, W) values, masked where non-finite or where ``mask`` is 0."""
    values = to_numpy(values).squeeze()
    invalid = ~np.isfinite(values)
    if mask is not None:
        invalid |= to_numpy(mask).squeeze() <= 0
    return np.ma.masked_array(values, invalid)


def colormap(name: str):
    """The named matplotlib colour map with masked pixels in ``MASKED``."""
    return matplotlib.colormaps[name].with_extremes(bad=MASKED)


def _negative_inverse(x):
    with np.errstate(divide="ignore"):  # depth 0 is masked; its colour is never looked up
        return -1.0 / x


def inverse_depth_norm(vmin: float, vmax: float) -> FuncNorm:
    """Colours linear in inverse depth (as the planes are), the colour bar still in metres."""
    return FuncNorm((_negative_inverse, _negative_inverse), vmin=vmin, vmax=vmax)


def panel_grid(rows: int, columns: int, aspect: float, table_rows: int = 0):
    """A figure of ``rows`` x ``columns`` map panels of ``aspect`` = H/W; returns (fig, axes).

    With ``table_rows`` > 0, one more full-width axes below the panels, for a table of that many
    rows, is the figure's last axes.
    """
    panel_height = PANEL_INCHES * aspect + 0.55         # 0.55 in for the title
    table_height = 0.3 * (table_rows + 1) + 0.4 if table_rows else 0.0
    fig = Figure(figsize=(columns * (PANEL_INCHES + 0.9), rows * panel_height + table_height),
                 dpi=DPI, layout="constrained")       # 0.9 in for each colour bar
    grid = fig.add_gridspec(rows + bool(table_rows), columns,
                            height_ratios=[panel_height] * rows + [table_height] * bool(table_rows))
    axes = np.array([[fig.add_subplot(grid[r, c]) for c in range(columns)] for r in range(rows)])
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    if table_rows:
        fig.add_subplot(grid[rows, :]).set_axis_off()
    return fig, axes


def _image(ax, values: np.ma.MaskedArray, cmap: str, norm, title: str, label: str,
           extend: str = "neither"):
    image = ax.imshow(values, cmap=colormap(cmap), norm=norm, interpolation="nearest")
    ax.set_title(title)
    # An inset keeps the bar exactly as tall as the picture, whatever its aspect.
    bar = ax.figure.colorbar(image, cax=ax.inset_axes([1.03, 0.0, 0.05, 1.0]), extend=extend)
    bar.set_label(f"{label}\ncolour map {cmap}", fontsize=9)
    return image


def image_panel(ax, image, title: str = "reference image"):
    """A (3, H, W) float image in [0, 1]."""
    ax.imshow(np.clip(to_numpy(image).transpose(1, 2, 0), 0, 1), interpolation="nearest")
    ax.set_title(title)


def depth_range(depth, mask=None) -> tuple[float, float]:
    """(min, max) of the finite positive depths (under ``mask``); (1, 2) where there are none."""
    values = _masked(depth, mask)
    values = values[(values > 0).filled(False)].compressed()
    if values.size == 0:
        return 1.0, 2.0
    low, high = float(values.min()), float(values.max())
    return low, max(high, low * 1.001)


def depth_panel(ax, depth, vrange: tuple[float, float], mask=None, title: str = "depth",
                unit: str = "m"):
    """Depth in ``unit`` (metres, or "SfM units" of a model of arbitrary scale) over ``vrange``;
    pixels outside it take the end colours."""
    values = _masked(depth, mask)
    values = np.ma.masked_where((values <= 0).filled(True), values)
    image = _image(ax, values, DEPTH_CMAP, inverse_depth_norm(*vrange), title,
                   f"depth ({unit}), inverse-depth scale", extend="both")
    image.colorbar.set_ticks(inverse_depth_ticks(*vrange))
    image.colorbar.ax.yaxis.set_major_formatter("{x:.3g}")
    return image


def inverse_depth_ticks(low: float, high: float = np.inf, count: int = 5) -> np.ndarray:
    """``count`` depths from ``high`` down to ``low``, evenly spaced in inverse depth (as the
    colours and the planes are), so that on an inverse-depth axis no two ticks crowd each
    other; ``high`` may be ``inf`` (plane 0), then the first tick is ``inf``."""
    with np.errstate(divide="ignore"):
        return 1.0 / np.linspace(1.0 / high, 1.0 / low, count)


def depth_tick_label(depth: float) -> str:
    return "inf" if np.isinf(depth) else f"{depth:.3g}"


def add_caption(fig: Figure, caption: Optional[str]) -> Figure:
    """``caption`` as the figure's title (nothing without one)."""
    if caption:
        fig.suptitle(caption, fontsize=11)
    return fig


def missing_panel(ax, text: str) -> None:
    """A panel that says what is missing where a map would be (e.g. ground-truth normals of a
    data set without them)."""
    ax.set_axis_off()
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10,
            color="0.35", wrap=True)


def has_normals(normal) -> bool:
    """Whether a normal map holds any normal (a sample without one may carry zeros)."""
    return normal is not None and bool((to_numpy(normal) != 0).any())


def error_panel(ax, error, vmax: float, relative: bool, mask=None, title: str = "error"):
    """|prediction - GT| in metres, or relative to the GT depth, from 0 to ``vmax``."""
    label = "relative error |Ẑ-Z|/Z" if relative else "absolute error |Ẑ-Z| (m)"
    return _image(ax, _masked(error, mask), ERROR_CMAP, Normalize(0.0, vmax), title, label,
                  extend="max")


def probability_panel(ax, values, title: str, label: str = "probability", mask=None,
                      vmax: float = 1.0):
    """A map of values in [0, 1] (plane probability, confidence, a share), shown 0 to ``vmax``."""
    return _image(ax, _masked(values, mask), PROBABILITY_CMAP, Normalize(0.0, vmax), title, label,
                  extend="neither" if vmax >= 1 else "max")


def normal_colors(normal: np.ndarray) -> np.ndarray:
    """(3, ...) camera-frame normals -> (..., 3) RGB of (n_x, -n_y, -n_z) / 2 + 1/2."""
    rgb = np.stack([normal[0], -normal[1], -normal[2]], -1) * 0.5 + 0.5
    return np.clip(rgb, 0.0, 1.0)


def normal_panel(ax, normal, mask=None, title: str = "normals", legend: bool = True):
    """(3, H, W) camera-frame normals as RGB, with the legend sphere to the right."""
    n = to_numpy(normal)
    valid = np.isfinite(n).all(0) & (np.abs(n).sum(0) > 0)
    if mask is not None:
        valid &= to_numpy(mask).squeeze() > 0
    rgb = np.where(valid[..., None], normal_colors(np.nan_to_num(n)), MASKED)
    ax.imshow(rgb, interpolation="nearest")
    ax.set_title(title)
    if legend:  # an inset's height is a fraction of the panel's: W/H keeps the sphere round
        normal_legend(ax.inset_axes([1.03, 0.05, 0.32, 0.32 * rgb.shape[1] / rgb.shape[0]]))


def normal_legend(ax, size: int = 65):
    """The colours of the normals of a sphere seen from the camera (the directions it faces)."""
    a, b = np.meshgrid(np.linspace(-1, 1, size), np.linspace(-1, 1, size))
    r2 = a * a + b * b
    # The visible hemisphere's normal at image offset (a, b) is (a, b, -sqrt(1 - a^2 - b^2)).
    sphere = np.stack([a, b, -np.sqrt(np.clip(1 - r2, 0, 1))])
    rgb = np.concatenate([normal_colors(sphere), (r2 <= 1)[..., None]], -1)
    ax.imshow(rgb, extent=(-1, 1, 1, -1), interpolation="nearest")
    ax.set_xlim(-1.35, 1.35)
    ax.set_ylim(1.35, -1.35)  # image rows down, as +y
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    for x, y, text in ((1.18, 0, "+x"), (-1.18, 0, "-x"), (0, 1.18, "+y"), (0, -1.18, "-y")):
        ax.text(x, y, text, fontsize=7, ha="center", va="center")
    ax.set_title("normal colours\n(centre: -z, facing)", fontsize=7)


def prediction_panels(axes: Sequence, sample: dict, output, vrange=None,
                      relative_vmax: float = 0.3) -> None:
    """Reference, GT depth, predicted depth, relative error, predicted and GT normals.

    ``axes`` has 6 entries (a missing normal map's panel says so); the depth maps share
    ``vrange`` (default: the GT's range).
    """
    gt = to_numpy(sample["depth"]).squeeze()
    depth = to_numpy(output.final_depth[0, 0])
    valid = np.isfinite(gt) & (gt > 0)
    vrange = vrange or depth_range(gt, valid)
    image_panel(axes[0], sample["ref_image"])
    depth_panel(axes[1], gt, vrange, valid, "ground-truth depth")
    depth_panel(axes[2], depth, vrange, title="predicted depth")
    error = np.abs(depth - gt) / np.where(valid, gt, 1.0)
    error_panel(axes[3], error, relative_vmax, relative=True, mask=valid, title="depth error")
    normals = [(output.final_normal, "predicted normals", "the model has no NNet"),
               (sample.get("normal"), "GT normals", "none in the data set for this image")]
    for ax, (normal, title, why) in zip(axes[4:], normals):
        if has_normals(normal):
            normal_panel(ax, normal[0] if normal.dim() == 4 else normal, title=title)
        else:
            missing_panel(ax, f"no {title}\n({why})")


def prediction_figure(sample: dict, output, vrange=None, caption: Optional[str] = None) -> Figure:
    """One image's inputs, prediction and errors (see :func:`prediction_panels`), titled
    ``caption`` (:func:`~nassd.pictures.figure_options.figure_caption`)."""
    height, width = sample["depth"].shape[-2:]
    fig, axes = panel_grid(2, 3, height / width)
    prediction_panels(axes.flat, sample, output, vrange)
    return add_caption(fig, caption)


# Row labels of the metrics table (evaluation/metrics.py's keys and units).
METRIC_LABELS = {"abs_rel": "Abs Rel", "abs_diff": "Abs diff (m)", "rmse": "RMSE (m)",
                 "delta_1_25": "δ < 1.25 (fraction)", "normal_mean": "normal mean error (°)",
                 "normal_pct_30": "normals within 30° (%)"}


def summary_figure(sample: dict, before, after, metrics: dict[str, dict],
                   caption: Optional[str] = None) -> Figure:
    """Input, GT, the untrained (``before``) and trained (``after``) predictions, and a table,
    titled ``caption`` (:func:`~nassd.pictures.figure_options.figure_caption`).

    The depth maps share the GT's range; ``metrics`` is ``{column title: {key: value}}`` with
    keys of :data:`METRIC_LABELS`.
    """
    height, width = sample["depth"].shape[-2:]
    keys = [k for k in METRIC_LABELS if any(k in values for values in metrics.values())]
    fig, axes = panel_grid(2, 4, height / width, table_rows=len(keys))
    gt = sample["depth"]
    vrange = depth_range(gt, torch.isfinite(gt) & (gt > 0))
    image_panel(axes[0, 0], sample["ref_image"], "input (reference view)")
    depth_panel(axes[0, 1], gt, vrange, gt > 0, "ground-truth depth")
    normal_legend(axes[1, 0])
    normals = [(sample.get("normal"), "ground-truth normals")]
    for output, state in ((before, "untrained"), (after, "trained")):
        depth_panel(axes[0, len(normals) + 1], output.final_depth[0, 0], vrange,
                    title=f"{state} prediction")
        normals.append((None if output.final_normal is None else output.final_normal[0],
                        f"{state} normals"))
    for ax, (normal, title) in zip(axes[1, 1:], normals):
        if has_normals(normal):
            normal_panel(ax, normal, title=title, legend=False)
        else:
            missing_panel(ax, f"no {title}")
    table = fig.axes[-1].table(
        cellText=[[f"{values[k]:.3f}" if k in values else "-" for values in metrics.values()]
                  for k in keys],
        rowLabels=[METRIC_LABELS[k] for k in keys], colLabels=list(metrics), loc="center",
        cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(10)
    table.scale(0.8, 1.4)
    return add_caption(fig, caption)


def map_figure(draw, values, *args, **kwargs) -> Figure:
    """A single map panel drawn by ``draw(ax, values, ...)`` (e.g. :func:`depth_panel`)."""
    height, width = to_numpy(values).shape[-2:]
    fig, axes = panel_grid(1, 1, height / width)
    draw(axes[0, 0], values, *args, **kwargs)
    return fig


def save_figure(fig: Figure, path: str | Path, fmt: str = "png") -> Path:
    """Write ``fig`` as ``path`` with the suffix of ``fmt`` (png, pdf, svg), atomically.

    A suffix of another figure format on ``path`` is replaced; any other is kept (a name may
    hold dots).
    """
    if fmt not in FORMATS:
        raise ValueError(f"figure format {fmt!r}: expected one of {', '.join(FORMATS)}")
    path = Path(path)
    if path.suffix.lstrip(".") in FORMATS:
        path = path.with_suffix("")
    path = path.with_name(f"{path.name}.{fmt}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        fig.savefig(tmp, format=fmt, dpi=DPI)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
