"""Photographic textures for the synthetic scenes: the photos that ship with scikit-image.

The photos are read as files (scikit-image itself is never imported): from the folder named by
the environment variable ``NASSD_TEXTURE_DIR`` if set (a copy made by :func:`copy_photos`, for a
machine without scikit-image), else from the ``data`` folder of the installed scikit-image.
Only PNG files are used, so every machine decodes the same pixels.

A photo is sampled through a mip pyramid (2x2 box filter per level) with trilinear filtering:
the level follows the pixel's footprint on the surface, so a texture seen from two nearby views
gives the same colours there (no aliasing), and texture coordinates outside the photo repeat it
mirrored (no seams).
"""

from __future__ import annotations

import functools
import importlib.util
import os
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from nassd.data.io import PathLike

TEXTURE_DIR_ENV = "NASSD_TEXTURE_DIR"
# Natural photographs (and one micrograph and a telescope image of the moon) among scikit-image's
# bundled PNGs; the synthetic charts, text and binary masks are left out.
PHOTOS = ("astronaut", "brick", "camera", "chelsea", "coffee", "coins", "grass", "gravel",
          "ihc", "moon", "motorcycle_left")


def photo_dir() -> Path:
    """The folder the photos are read from (see the module docstring)."""
    if os.environ.get(TEXTURE_DIR_ENV):
        folder = Path(os.environ[TEXTURE_DIR_ENV])
        if not folder.is_dir():
            raise FileNotFoundError(f"{TEXTURE_DIR_ENV}={folder}: no such folder")
        return folder
    spec = importlib.util.find_spec("skimage")
    if spec is None or spec.origin is None:
        raise FileNotFoundError(
            "photographic textures need scikit-image's data images: install scikit-image, or "
            f"set {TEXTURE_DIR_ENV} to a folder of them (nassd.data.synthetic.textures.copy_photos)")
    return Path(spec.origin).parent / "data"


def copy_photos(dest: PathLike) -> list[Path]:
    """Copy the photos into ``dest`` (for ``NASSD_TEXTURE_DIR`` on another machine)."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    source = photo_dir()
    return [Path(shutil.copy2(source / f"{name}.png", dest / f"{name}.png")) for name in PHOTOS]


def photo_pyramid(name: str) -> tuple[np.ndarray, ...]:
    """Mip levels of a photo, float32 (h, w, 3) in [0, 1]; level l+1 averages 2x2 of level l."""
    path = photo_dir() / f"{name}.png"
    if not path.is_file():
        raise FileNotFoundError(f"texture photo {path}: no such file (known: {', '.join(PHOTOS)})")
    return _pyramid(path)


@functools.lru_cache(maxsize=None)
def _pyramid(path: Path) -> tuple[np.ndarray, ...]:
    with Image.open(path) as image:
        level = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    levels = [level]
    while min(level.shape[:2]) >= 2:
        h, w = level.shape[0] // 2 * 2, level.shape[1] // 2 * 2
        level = level[:h, :w].reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))
        levels.append(level)
    return tuple(levels)


def _mirror(index: np.ndarray, size: int) -> np.ndarray:
    """Integer texel indices folded into [0, size) by mirrored repetition."""
    folded = np.mod(index, 2 * size)
    return np.where(folded >= size, 2 * size - 1 - folded, folded)


def sample_photo(name: str, crop: tuple[int, int, int, int], x: np.ndarray, y: np.ndarray,
                 level: np.ndarray) -> np.ndarray:
    """Trilinear lookup of (M,) level-0 texel coordinates in a crop of a photo.

    Args:
        name: one of :data:`PHOTOS`. crop: (x0, y0, width, height) in level-0 texels; the crop
            repeats mirrored outside itself. x, y: texel coordinates relative to the crop
            (texel centres at integers). level: (M,) mip level, fractional.
    Returns:
        (M, 3) float64 RGB.
    """
    levels = photo_pyramid(name)
    level = np.clip(level, 0.0, len(levels) - 1.0)
    low = np.minimum(np.floor(level).astype(np.int64), len(levels) - 2) if len(levels) > 1 \
        else np.zeros(len(level), np.int64)
    out = np.zeros((len(x), 3))
    for l in np.unique(low):
        on = np.nonzero(low == l)[0]
        fine = _bilinear(levels, l, crop, x[on], y[on])
        if len(levels) == 1:
            out[on] = fine
            continue
        coarse = _bilinear(levels, l + 1, crop, x[on], y[on])
        w = (level[on] - l)[:, None]
        out[on] = (1 - w) * fine + w * coarse
    return out


def _bilinear(levels, l: int, crop, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    image = levels[l]
    scale = 2.0 ** l
    x0, y0 = crop[0] // 2 ** l, crop[1] // 2 ** l
    width = max(1, min(crop[2] // 2 ** l, image.shape[1] - x0))
    height = max(1, min(crop[3] // 2 ** l, image.shape[0] - y0))
    # level-0 texel centre c lies at (c + 0.5) / 2^l - 0.5 in level l (box-filter alignment)
    u = (x + 0.5) / scale - 0.5
    v = (y + 0.5) / scale - 0.5
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = (u - iu)[:, None], (v - iv)[:, None]
    cols = [x0 + _mirror(iu, width), x0 + _mirror(iu + 1, width)]
    rows = [y0 + _mirror(iv, height), y0 + _mirror(iv + 1, height)]
    top = (1 - fu) * image[rows[0], cols[0]] + fu * image[rows[0], cols[1]]
    bottom = (1 - fu) * image[rows[1], cols[0]] + fu * image[rows[1], cols[1]]
    return (1 - fv) * top + fv * bottom
