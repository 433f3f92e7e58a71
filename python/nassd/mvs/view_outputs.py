"""The files of one predicted view: depth, normals, confidence (arrays and figures), points.

Written by ``nassd infer`` for its reference image and by ``nassd reconstruct`` for every
view::

    depth.npy / depth.png            (H, W) float32 depth / map with a colour bar
    normal.npy / normal.png          (3, H, W) camera-frame unit normals / RGB of (x, -y, -z)
                                     with its legend sphere
    confidence.npy / confidence.png  the largest plane probability per pixel, in [0, 1]
    points.ply                       coloured 3D points in reference-camera coordinates

The ``.npy`` arrays are the results; the figures (PNG, or ``fmt``) are for looking.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from nassd.data.geometry import backproject
from nassd.data.ply import write_ply


def view_folder_names(names: list[str]) -> list[Path]:
    """Each image's folder under ``views/``: its name without the suffix (``a.jpg`` -> ``a``),
    or with the suffix's dot made ``_`` where images differ only by suffix (``a.jpg`` and
    ``a.png`` -> ``a_jpg`` and ``a_png``), so that no two views write into one folder."""
    stems = [Path(name).with_suffix("") for name in names]
    clashing = {stem for stem in stems if stems.count(stem) > 1}
    return [stem.with_name(f"{stem.name}_{Path(name).suffix.lstrip('.')}") if stem in clashing
            else stem for name, stem in zip(names, stems)]


def write_outputs(out_dir: Path, sample: dict, output, max_depth: float,
                  min_confidence: float = 0.0, fmt: str = "png", vrange=None,
                  unit: str = "m") -> dict[str, Path]:
    """Write the files listed in the module docstring; returns them by name.

    The depth picture spans ``vrange`` (default: this view's depths), its colour bar in
    ``unit`` (the poses' unit: "m", or "SfM units" for a model of arbitrary scale).
    """
    # matplotlib loads when a view is drawn, not with the CLI (figure_options.py)
    from nassd.pictures.figures import (depth_panel, depth_range, map_figure, normal_panel,
                                        probability_panel, save_figure)
    out_dir.mkdir(parents=True, exist_ok=True)
    depth = output.final_depth[0, 0].float().cpu().numpy()
    confidence = output.probability[0].float().amax(0).cpu().numpy()
    arrays = {"depth": depth, "confidence": confidence}
    figures = {"depth": map_figure(depth_panel, depth, vrange or depth_range(depth),
                                   title="depth", unit=unit),
               "confidence": map_figure(probability_panel, confidence, "confidence",
                                        "largest plane probability")}
    if output.final_normal is not None:
        arrays["normal"] = output.final_normal[0].float().cpu().numpy()
        figures["normal"] = map_figure(normal_panel, arrays["normal"], title="normals")
    written = {}
    for name, value in arrays.items():
        written[f"{name}.npy"] = out_dir / f"{name}.npy"
        np.save(written[f"{name}.npy"], value.astype(np.float32))
    for name, figure in figures.items():
        path = save_figure(figure, out_dir / name, fmt)
        written[path.name] = path
    keep = np.isfinite(depth) & (depth > 0) & (depth <= max_depth) & (confidence >= min_confidence)
    points = backproject(torch.from_numpy(depth).double()[None, None], sample["K"].double()[None])
    points = points[0].permute(1, 2, 0).numpy()[keep].astype(np.float32)
    image = sample["ref_image"].permute(1, 2, 0).numpy()
    colors = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)[keep]
    write_ply(out_dir / "points.ply", points, colors)
    written["points.ply"] = out_dir / "points.ply"
    return written
