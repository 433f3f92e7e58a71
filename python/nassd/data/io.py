"""File readers and writers shared by the dataset modules.

Every reader raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file for
one it cannot decode (truncated, wrong shape, wrong type), so a dataset never yields garbage.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from PIL import Image

PathLike = str | os.PathLike


def _require_file(path: PathLike) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    return path


def read_rgb(path: PathLike) -> np.ndarray:
    """Read an 8-bit colour image (JPEG, PNG, ...) as a (H, W, 3) uint8 array."""
    path = _require_file(path)
    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()
    except Image.DecompressionBombError as error:
        # PIL refuses images of more than 2 * Image.MAX_IMAGE_PIXELS pixels before decoding.
        raise ValueError(f"{path}: too many pixels to read ({error}); resize the image "
                         "beforehand") from error
    except (OSError, ValueError, SyntaxError) as error:
        raise ValueError(f"{path}: cannot decode image ({error})") from error


def write_rgb(path: PathLike, image: np.ndarray) -> None:
    """Write a (H, W, 3) uint8 array; the format follows the suffix (PNG is lossless)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"{path}: expected a (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    Image.fromarray(image).save(path)


def read_npy(path: PathLike, ndim: int | None = None) -> np.ndarray:
    """Read a ``.npy`` array, checking its number of dimensions when ``ndim`` is given."""
    path = _require_file(path)
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise ValueError(f"{path}: cannot read .npy array ({error})") from error
    if ndim is not None and array.ndim != ndim:
        raise ValueError(f"{path}: expected a {ndim}-D array, got shape {array.shape}")
    return array


def read_matrix(path: PathLike, shape: tuple[int, int]) -> np.ndarray:
    """Read a whitespace-separated text matrix of exactly ``shape`` as float64; values must be finite."""
    rows = read_text_rows(path, shape[1])
    if rows.shape != shape:
        raise ValueError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, got {rows.shape[0]} rows")
    if not np.isfinite(rows).all():
        raise ValueError(f"{path}: matrix has non-finite values")
    return rows


def read_text_rows(path: PathLike, columns: int) -> np.ndarray:
    """Read a text file of rows of ``columns`` numbers each as a (N, columns) float64 array.

    Non-finite entries (``nan``, ``inf``) are kept: callers decide what they mean.
    """
    path = _require_file(path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(word) for word in line.split()]
        except ValueError as error:
            raise ValueError(f"{path}:{number}: not a row of numbers ({error})") from error
        if len(values) != columns:
            raise ValueError(f"{path}:{number}: expected {columns} numbers, got {len(values)}")
        rows.append(values)
    if not rows:
        raise ValueError(f"{path}: file has no rows")
    return np.asarray(rows, dtype=np.float64)


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM image as float32, (H, W) for ``Pf`` or (H, W, 3) for ``PF``, first row at the top.

    PFM: a header ``PF``/``Pf``, ``W H``, and a scale whose sign gives the byte order (negative:
    little-endian), then the rows bottom-up.
    """
    path = _require_file(path)
    data = path.read_bytes()
    match = re.match(rb"(PF|Pf)\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", data)
    if match is None:
        raise ValueError(f"{path}: not a PFM file (bad header)")
    channels = 3 if match.group(1) == b"PF" else 1
    width, height = int(match.group(2)), int(match.group(3))
    scale = float(match.group(4))
    if scale == 0:
        raise ValueError(f"{path}: PFM scale must be non-zero")
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    count = width * height * channels
    payload = data[match.end():]
    if len(payload) < count * 4:
        raise ValueError(f"{path}: truncated PFM, expected {count * 4} data bytes, got {len(payload)}")
    array = np.frombuffer(payload, dtype=dtype, count=count).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(array.reshape(shape)[::-1])


def write_pfm(path: PathLike, array: np.ndarray) -> None:
    """Write a (H, W) or (H, W, 3) array as little-endian PFM (scale -1), rows bottom-up."""
    array = np.asarray(array)
    if array.ndim == 2:
        header = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        header = b"PF"
    else:
        raise ValueError(f"{path}: PFM holds (H, W) or (H, W, 3) arrays, got {array.shape}")
    height, width = array.shape[:2]
    with open(path, "wb") as file:
        file.write(header + b"\n%d %d\n-1.0\n" % (width, height))
        file.write(np.ascontiguousarray(array[::-1], dtype="<f4").tobytes())


def read_png16(path: PathLike) -> np.ndarray:
    """Read a single-channel 16-bit PNG (KITTI disparity, ScanNet depth) as a (H, W) uint16 array."""
    path = _require_file(path)
    try:
        with Image.open(path) as image:
            if image.mode not in ("I;16", "I;16B", "I"):
                raise ValueError(f"expected a single-channel 16-bit image, got mode {image.mode}")
            array = np.asarray(image)
    except (OSError, SyntaxError, ValueError) as error:
        raise ValueError(f"{path}: cannot read 16-bit PNG ({error})") from error
    if array.min(initial=0) < 0 or array.max(initial=0) > 65535:
        raise ValueError(f"{path}: values outside the 16-bit range")
    return array.astype(np.uint16)


def write_png16(path: PathLike, array: np.ndarray) -> None:
    """Write a (H, W) uint16 array as a 16-bit grayscale PNG."""
    if array.ndim != 2 or array.dtype != np.uint16:
        raise ValueError(f"{path}: expected a (H, W) uint16 array, got {array.shape} {array.dtype}")
    Image.fromarray(array).save(path, format="PNG")
