"""Pictures of the network's insides (``nassd viz``): the paper's diagnostic figures of one sample (PNG, or ``--figure-format``).

- ``overview.png``: reference image, ground-truth and predicted depth, relative error, normals.
- ``probability_offsets.png``: the plane-probability volume sliced relative to each pixel's
  ground-truth plane k*: the maps p_{k*+o}(u, v) for offsets o = -2..2 — a well-matched pixel is
  bright at o = 0 and dark elsewhere.
- ``probability_row.png``: the volume along one image row (columns across, plane index down,
  the planes' depths on the right axis), the ground-truth plane of each column and the
  predicted depth marked.
- ``distributions.png``: the softmax distribution over the planes at chosen pixels against the
  planes' depths (plane index on the top axis), the ground truth and the prediction marked.
- ``nnet_slices.png``: NNet's output on each of its D/8 depth slices before the slices are
  summed and normalised into the normal map — each slice's direction (as a normal map) and
  magnitude (its share of the sum), showing which depth range decides the normal where; at
  most :data:`SLICE_COLUMNS` slices a row.

Every figure is titled with the model and the sample where the caller names them
(``caption``, :func:`~nassd.pictures.figure_options.figure_caption`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.figure import Figure

from nassd.models import voxel_coordinates
from nassd.models.inference import run_model, to_device
from nassd.pictures.figures import (PANEL_INCHES, PROBABILITY_CMAP, add_caption, colormap,
                                    depth_tick_label, inverse_depth_ticks, normal_panel,
                                    panel_grid, prediction_figure, probability_panel,
                                    save_figure, to_numpy)

SLICE_COLUMNS = 4            # NNet slices a row of nnet_slices.png (1560 px wide at most)


def plane_index(depth: torch.Tensor, mindepth: float, num_planes: int) -> torch.Tensor:
    """Fractional plane index of depths: plane k is at ``mindepth * D / k`` (DESIGN §2)."""
    return mindepth * num_planes / depth


def default_pixels(valid: torch.Tensor, count: int = 4) -> list[tuple[int, int]]:
    """``count`` (u, v) pixels with ground truth, spread over the image."""
    height, width = valid.shape
    candidates = [(width * i // 4, height * j // 4) for j in (1, 2, 3) for i in (1, 2, 3)]
    chosen = [p for p in candidates if valid[p[1], p[0]]]
    return (chosen or candidates)[:count]


def nnet_slice_outputs(model, batch: dict, ops: str) -> Optional[torch.Tensor]:
    """(S, 3, h, w) output of NNet's slice network on each slice, before the normalised sum.

    NNet's forward is rerun on its own input (caught by a hook) up to the slice network, whose
    ``reduce="none"`` gives the per-slice terms that ``normalized_sum`` would add up.
    """
    head = model.mvdnet.nnet
    if head is None:
        return None
    captured = {}
    hook = head.register_forward_hook(lambda m, args, out: captured.update(args=args))
    try:
        run_model(model, batch)
    finally:
        hook.remove()
    volume, depths, K = captured["args"][:3]
    h, w = volume.shape[-2:]
    with torch.no_grad():
        coords = voxel_coordinates(depths, K, h, w, dtype=torch.float32)
        x = head.wc0(torch.cat([coords.to(volume.dtype), volume], 1))
        for pool in head.pools:
            x = pool(x)
        per_slice = head.slices(x, reduce="none", ops=ops)        # (B, 3, S, h, w)
    return per_slice[0].permute(1, 0, 2, 3).float().cpu()


def offsets_figure(maps: list, offsets: range, mask, vmax: float) -> Figure:
    """The maps p_{k*+o}(u, v) of the plane-probability volume, one panel per offset ``o``,
    on one colour scale from 0 to ``vmax``."""
    height, width = maps[0].shape[-2:]
    fig, axes = panel_grid(1, len(maps), height / width)
    for ax, values, o in zip(axes.flat, maps, offsets):
        probability_panel(ax, values, f"p at GT plane {o:+d}", mask=mask, vmax=vmax)
    return fig


def _plane_depth_axis(ax, mindepth: float, num_planes: int) -> None:
    """A right axis beside the plane-index y axis, labelled with the planes' depths (m), from
    plane 0 (inf) to the nearest plane, evenly spaced as the planes are."""
    depths = inverse_depth_ticks(mindepth * num_planes / (num_planes - 1))
    secondary = ax.secondary_yaxis("right")
    secondary.set_yticks(plane_index(depths, mindepth, num_planes),
                         [depth_tick_label(d) for d in depths])
    secondary.set_ylabel("depth of the plane (m)")



def probability_row_figure(slab, row: int, gt_planes, predicted_planes, mindepth: float) -> Figure:
    """The (D, W) probabilities of one image row, plane index down, GT and prediction marked.

    ``gt_planes``/``predicted_planes``: (W,) fractional plane indices (NaN: no ground truth).
    """
    slab = to_numpy(slab)
    num_planes, width = slab.shape
    fig = Figure(figsize=(2 * PANEL_INCHES + 1.5, PANEL_INCHES + 0.8), layout="constrained")
    ax = fig.subplots()
    vmax = max(float(slab.max()), 1e-6)  # a diffuse distribution is dark on a 0-1 scale
    image = ax.imshow(slab, aspect="auto", interpolation="nearest",
                      cmap=colormap(PROBABILITY_CMAP), vmin=0.0,
                      vmax=vmax, extent=(-0.5, width - 0.5, num_planes - 0.5, -0.5))
    columns = np.arange(width)
    ax.plot(columns, to_numpy(gt_planes), "o", color="white", markersize=3,
            markeredgecolor="black", markeredgewidth=0.5, label="ground truth")
    ax.plot(columns, to_numpy(predicted_planes), "-", color="red", linewidth=1.2,
            label="prediction")
    ax.set_xlabel("image column u (px)")
    ax.set_ylabel("plane index k")
    ax.set_title(f"plane probability along row v = {row}")
    ax.legend(loc="lower right", fontsize=8)
    _plane_depth_axis(ax, mindepth, num_planes)
    bar = fig.colorbar(image, ax=ax, pad=0.02)
    bar.set_label(f"probability (0 to the row's largest)\ncolour map {PROBABILITY_CMAP}")
    return fig


def distributions_figure(curves: list, pixels: list, gt_depths: list, predicted_depths: list,
                         mindepth: float) -> Figure:
    """p(plane) against the planes' depths at each pixel, the plane index on the top axis.

    ``curves``: (D,) distributions; ``gt_depths``: metres or None where there is no ground truth.
    The x axis is linear in inverse depth, as the planes are spaced (plane 0, at infinity, is at
    its left end), and labelled in metres.
    """
    columns = min(2, len(curves))
    rows = -(-len(curves) // columns)
    fig = Figure(figsize=(4.8 * columns, 3.4 * rows), layout="constrained")
    axes = fig.subplots(rows, columns, squeeze=False)
    for ax in axes.flat[len(curves):]:
        ax.set_axis_off()
    for ax, curve, (u, v), gt, predicted in zip(axes.flat, curves, pixels, gt_depths,
                                                predicted_depths):
        curve = to_numpy(curve)
        far = mindepth * len(curve)                       # plane k is at depth far / k
        ax.plot(np.arange(len(curve)) / far, curve, ".-", color="tab:blue", label="p(plane)")
        if gt is not None:
            ax.axvline(1 / gt, color="tab:red", linestyle="--", label=f"ground truth {gt:.2f} m")
        ax.axvline(1 / predicted, color="black", linewidth=1,
                   label=f"prediction {predicted:.2f} m")
        depths = inverse_depth_ticks(far / (len(curve) - 1))     # plane 0 (inf) to the nearest
        ax.set_xticks(1 / depths, [depth_tick_label(d) for d in depths])
        ax.set_xlim(-0.5 / far, (len(curve) - 0.5) / far)
        ax.set_ylim(0, max(1e-3, float(curve.max())) * 1.15)
        ax.set_xlabel("depth (m), inverse-depth spacing")
        ax.set_ylabel("probability")
        ax.set_title(f"pixel u={u}, v={v}", fontsize=10)
        # k = far / depth: linear in the x axis's inverse depth.
        top = ax.secondary_xaxis("top", functions=(lambda x, f=far: x * f, lambda k, f=far: k / f))
        top.set_xlabel("plane index k")
        ax.legend(fontsize=7, loc="upper right")
    return fig


def nnet_slices_figure(directions, shares, num_planes: int, mindepth: float) -> Figure:
    """Each NNet slice's direction (as a normal map) above its share of the sum, a column a
    slice, at most :data:`SLICE_COLUMNS` slices a row (more wrap to the next pair of rows).

    ``directions``: (S, 3, h, w) unit vectors; ``shares``: (S, h, w) in [0, 1].
    """
    count = len(directions)
    height, width = directions.shape[-2:]
    columns = min(count, SLICE_COLUMNS)
    rows = -(-count // columns)
    fig, axes = panel_grid(2 * rows, columns, height / width)
    for s in range(count, rows * columns):             # the last row's empty cells
        row = 2 * (s // columns)
        for ax in axes[row:row + 2, s % columns]:
            ax.set_axis_off()
    per_slice = num_planes // count
    for s in range(count):
        row, column = 2 * (s // columns), s % columns
        first, last = s * per_slice, (s + 1) * per_slice - 1
        far = "inf" if first == 0 else f"{mindepth * num_planes / first:.3g}"
        span = f"slice {s}: planes {first}-{last}\n({far} to {mindepth * num_planes / last:.3g} m)"
        normal_panel(axes[row, column], directions[s], title=f"{span}\ndirection",
                     legend=s == columns - 1)
        probability_panel(axes[row + 1, column], shares[s], f"slice {s}: share",
                          "|slice| / sum of |slice|")
    return fig


def draw_all(model, sample: dict, out_dir: Path, device: torch.device, ops: str,
             pixels: Optional[list[tuple[int, int]]] = None, fmt: str = "png",
             caption: Optional[str] = None) -> list[Path]:
    """Write the figures of the module docstring for one sample, each titled ``caption`` (the
    model and the sample: :func:`~nassd.pictures.figure_options.figure_caption`); returns their
    paths."""

    def save(fig: Figure, name: str) -> Path:
        return save_figure(add_caption(fig, caption), out_dir / name, fmt)

    mvdnet = model.mvdnet
    D, mindepth = mvdnet.num_planes, mvdnet.mindepth
    batch = to_device({k: v[None] for k, v in sample.items() if isinstance(v, torch.Tensor)},
                      device)
    output = run_model(model, batch, return_probability=True)
    output = dataclasses.replace(output, **{f.name: getattr(output, f.name).cpu()
                                            for f in dataclasses.fields(output)
                                            if getattr(output, f.name) is not None})
    probability = output.probability[0].float()                         # (D, H, W)
    depth = output.final_depth[0, 0].float()
    gt = sample["depth"][0].float()
    valid = torch.isfinite(gt) & (gt >= mindepth) & (gt <= mindepth * D)
    gt_plane = plane_index(gt.clamp_min(1e-6), mindepth, D)
    written = [save(prediction_figure(sample, output), "overview")]

    k_star = gt_plane.round().long().clamp(0, D - 1)
    offsets = range(-2, 3)
    maps = [probability.gather(0, (k_star + o).clamp(0, D - 1)[None])[0] for o in offsets]
    vmax = max(float(torch.stack(maps)[:, valid].max()) if valid.any() else 1.0, 1e-6)
    written.append(save(offsets_figure(maps, offsets, valid, vmax), "probability_offsets"))

    row = gt.shape[0] // 2 if pixels is None else pixels[0][1]
    gt_row = torch.where(valid[row], gt_plane[row], torch.nan)
    written.append(save(
        probability_row_figure(probability[:, row, :], row, gt_row,
                               plane_index(depth[row], mindepth, D), mindepth),
        "probability_row"))

    pixels = pixels or default_pixels(valid)
    for u, v in pixels:
        if not (0 <= v < gt.shape[0] and 0 <= u < gt.shape[1]):
            raise ValueError(f"--pixel {u},{v} is outside the {gt.shape[1]}x{gt.shape[0]} image")
    written.append(save(distributions_figure(
        [probability[:, v, u] for u, v in pixels], pixels,
        [float(gt[v, u]) if valid[v, u] else None for u, v in pixels],
        [float(depth[v, u]) for u, v in pixels], mindepth), "distributions"))

    slices = nnet_slice_outputs(model, batch, ops)
    if slices is not None:
        magnitude = slices.norm(dim=1)                                     # (S, h, w)
        share = magnitude / magnitude.sum(0, keepdim=True).clamp_min(1e-12)
        written.append(save(nnet_slices_figure(F.normalize(slices, dim=1), share, D, mindepth),
                            "nnet_slices"))
    return written
