"""COLMAP's dense array files (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

A file is the ASCII header ``width&height&channels&`` followed by ``width * height *
channels`` little-endian float32 values. COLMAP's ``Mat<T>`` (``src/colmap/mvs/mat.h``) keeps
element (row, col, channel) at ``channel * width * height + row * width + col``: one plane per
channel, each plane row by row — a C-order (channels, height, width) array, the layout of this
package's (C, H, W) maps. (Read in Fortran order as (width, height, channels), the same bytes;
pycolmap 4.2.1's ``NormalMap.to_array`` / ``from_array`` copy the buffer into an (H, W, 3) array
as it is, so their "channels" are not the file's.)

Depth maps hold z-depth in the model's units, 0 where there is none (COLMAP's fusion skips
depths <= 0). Normal maps hold unit normals in the camera's frame (OpenCV axes, as here),
pointing towards the camera (``n · ray <= 0``, as COLMAP's PatchMatch orients them and as
DESIGN.md §2 does), 0 where there is none.

A map's pixel (row, col) is the image's pixel (row, col) at the map's resolution; COLMAP
scales the model's intrinsics to the map's width and height, as ``data/resample.py`` does.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nassd.data.io import PathLike

# The header is three decimal integers and three '&': never longer than this.
_MAX_HEADER = 64


def read_array(path: PathLike) -> np.ndarray:
    """A COLMAP dense array file as a (channels, height, width) float32 array."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such COLMAP array file: {path}")
    data = path.read_bytes()
    fields, start = [], 0
    for _ in range(3):
        end = data.find(b"&", start, _MAX_HEADER)
        if end < 0:
            break
        fields.append(data[start:end])
        start = end + 1
    try:
        width, height, channels = (int(f) for f in fields)
    except ValueError:
        width = height = channels = 0
    if len(fields) != 3 or min(width, height, channels) < 1:
        raise ValueError(f"{path}: not a COLMAP array file (expected a header "
                         f"'width&height&channels&' of positive integers, then float32 data)")
    count = width * height * channels
    if len(data) - start != 4 * count:
        raise ValueError(f"{path}: header says {width}x{height}x{channels} = {count} floats, "
                         f"the file holds {(len(data) - start) / 4:g}")
    return np.frombuffer(data, "<f4", count, start).astype(np.float32).reshape(
        channels, height, width)


def write_array(path: PathLike, array: np.ndarray) -> Path:
    """Write a (height, width) or (channels, height, width) array as a COLMAP dense array file.

    Written to a temporary file and renamed, so a reader never sees half a map.
    """
    path = Path(path)
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or min(array.shape) < 1:
        raise ValueError(f"{path}: expected a (H, W) or (C, H, W) array with no empty axis, "
                         f"got shape {array.shape}")
    channels, height, width = array.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as file:
            file.write(f"{width}&{height}&{channels}&".encode("ascii"))
            file.write(np.ascontiguousarray(array, "<f4").tobytes())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_depth_map(path: PathLike) -> np.ndarray:
    """A COLMAP depth map as an (H, W) float32 array; 0 where COLMAP has no depth."""
    array = read_array(path)
    if array.shape[0] != 1:
        raise ValueError(f"{path}: a depth map has 1 channel, this file has {array.shape[0]}")
    return array[0]


def read_normal_map(path: PathLike) -> np.ndarray:
    """A COLMAP normal map as a (3, H, W) float32 array (camera frame; module docstring)."""
    array = read_array(path)
    if array.shape[0] != 3:
        raise ValueError(f"{path}: a normal map has 3 channels, this file has {array.shape[0]}")
    return array


def depth_for_colmap(depth: np.ndarray) -> np.ndarray:
    """An (H, W) depth map as COLMAP stores it: NaN, inf and non-positive values become 0."""
    depth = np.asarray(depth, np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))


def normals_for_colmap(normals: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """A (3, H, W) camera-frame normal map as COLMAP stores it: unit length, 0 where the depth or
    the normal is missing."""
    normals = np.asarray(normals, np.float64)
    norm = np.linalg.norm(normals, axis=0)
    valid = np.isfinite(norm) & (norm > 1e-12) & (depth_for_colmap(depth) > 0)
    unit = normals / np.where(valid, norm, 1.0)
    return np.where(valid[None], unit, 0.0).astype(np.float32)
