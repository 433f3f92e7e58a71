"""Pictures with Pillow alone: colour maps, normal maps, captioned tiles and simple line plots.

Arrays are (H, W, 3) uint8 RGB. Invalid pixels (non-finite, or outside a given mask) are black.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

# Polynomial fit of Google's Turbo colour map (A. Mikhailov, 2019; fit by R. Du), x in [0, 1].
_TURBO = np.array([
    [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
    [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
    [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973],
])


def _numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def turbo(x: np.ndarray) -> np.ndarray:
    """Turbo colours of values in [0, 1] (clipped), as float RGB in [0, 1], shape (..., 3)."""
    x = np.clip(x, 0.0, 1.0)[..., None]
    powers = x ** np.arange(6)
    return np.clip(powers @ _TURBO.T, 0.0, 1.0)


def colorize(values, vmin: Optional[float] = None, vmax: Optional[float] = None,
             mask=None) -> np.ndarray:
    """A (H, W) map in Turbo colours, ``vmin``/``vmax`` defaulting to the 2nd/98th percentile."""
    values = _numpy(values).squeeze()
    valid = np.isfinite(values)
    if mask is not None:
        valid &= _numpy(mask).squeeze() > 0
    if not valid.any():
        return np.zeros(values.shape + (3,), np.uint8)
    lo = np.percentile(values[valid], 2) if vmin is None else vmin
    hi = np.percentile(values[valid], 98) if vmax is None else vmax
    scaled = (values - lo) / max(hi - lo, 1e-12)
    rgb = turbo(np.where(valid, scaled, 0.0))
    rgb[~valid] = 0
    return (rgb * 255 + 0.5).astype(np.uint8)


def depth_picture(depth, vmin: Optional[float] = None, vmax: Optional[float] = None,
                  mask=None) -> np.ndarray:
    """Depth shown as inverse depth (near = red, far = blue), which spreads the near range."""
    depth = _numpy(depth).squeeze()
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= _numpy(mask).squeeze() > 0
    inverse = np.where(valid, 1.0 / np.where(valid, depth, 1.0), np.nan)
    return colorize(inverse, None if vmax is None else 1.0 / vmax,
                    None if vmin is None else 1.0 / vmin)


def normal_picture(normal, mask=None) -> np.ndarray:
    """(3, H, W) camera-frame normals as RGB of (n_x, -n_y, -n_z): facing the camera is blue."""
    n = _numpy(normal)
    rgb = np.stack([n[0], -n[1], -n[2]], -1) * 0.5 + 0.5
    valid = np.isfinite(n).all(0) & (np.abs(n).sum(0) > 0)
    if mask is not None:
        valid &= _numpy(mask).squeeze() > 0
    rgb = np.where(valid[..., None], np.clip(rgb, 0, 1), 0.0)
    return (rgb * 255 + 0.5).astype(np.uint8)


def image_picture(image) -> np.ndarray:
    """A (3, H, W) float image in [0, 1] as uint8 RGB."""
    return (np.clip(_numpy(image).transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)
    return path


def tile(pictures: Sequence[np.ndarray], captions: Sequence[str] = (), columns: int = 4,
         scale: int = 1) -> np.ndarray:
    """Pictures of one size on a grid, each with an optional caption above it."""
    if not pictures:
        raise ValueError("tile needs at least one picture")
    height, width = pictures[0].shape[:2]
    height, width = height * scale, width * scale
    caption_h = 12 if captions else 0
    columns = min(columns, len(pictures))
    rows = -(-len(pictures) // columns)
    canvas = Image.new("RGB", (columns * width, rows * (height + caption_h)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default()
    for i, picture in enumerate(pictures):
        x, y = (i % columns) * width, (i // columns) * (height + caption_h)
        image = Image.fromarray(picture)
        if scale != 1:
            image = image.resize((width, height), Image.NEAREST)
        canvas.paste(image, (x, y + caption_h))
        if i < len(captions):
            draw.text((x + 2, y), captions[i], fill=(0, 0, 0), font=font)
    return np.asarray(canvas)


def prediction_overview(pictures: list, captions: list, output, sample: dict,
                        scale: int) -> np.ndarray:
    """The depth ``pictures`` of one sample followed by its predicted and GT normals, tiled."""
    if output.final_normal is not None:
        pictures.append(normal_picture(output.final_normal[0]))
        captions.append("predicted normal")
    if "normal" in sample:
        pictures.append(normal_picture(sample["normal"]))
        captions.append("GT normal")
    return tile(pictures, captions, columns=3, scale=scale)


def line_plot(series: Sequence[Sequence[float]], colors: Sequence[tuple] = ((31, 119, 180),),
              markers: Sequence[float] = (), title: str = "", xlabel: str = "",
              size: tuple[int, int] = (200, 320)) -> np.ndarray:
    """Curves over x = 0..n-1 with axes, a title and dashed vertical ``markers`` at given x.

    Returns an (H, W, 3) uint8 picture of ``size`` = (H, W); the y axis runs from 0 to the
    largest value.
    """
    height, width = size
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default()
    left, right, top, bottom = 34, 8, 16, 20
    n = max(len(s) for s in series)
    peak = max(max((float(v) for v in s), default=0.0) for s in series) or 1.0

    def to_xy(i: float, value: float) -> tuple[float, float]:
        x = left + (width - left - right) * i / max(n - 1, 1)
        y = height - bottom - (height - top - bottom) * value / peak
        return x, y

    draw.rectangle([left, top, width - right, height - bottom], outline=(0, 0, 0))
    for marker in markers:
        x, _ = to_xy(marker, 0)
        for y in range(top, height - bottom, 6):
            draw.line([(x, y), (x, min(y + 3, height - bottom))], fill=(214, 39, 40))
    for i, values in enumerate(series):
        points = [to_xy(j, float(v)) for j, v in enumerate(values)]
        draw.line(points, fill=colors[i % len(colors)], width=2)
    draw.text((left, 2), title, fill=(0, 0, 0), font=font)
    draw.text((2, top), f"{peak:.2f}", fill=(0, 0, 0), font=font)
    draw.text((2, height - bottom - 10), "0", fill=(0, 0, 0), font=font)
    draw.text((left, height - bottom + 4), f"0  {xlabel}  {n - 1}", fill=(0, 0, 0), font=font)
    return np.asarray(canvas)
