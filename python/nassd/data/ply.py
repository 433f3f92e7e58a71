"""Point clouds as binary PLY files: positions, RGB colours and optionally normals."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray,
              normals: Optional[np.ndarray] = None) -> Path:
    """Binary little-endian PLY of (N, 3) float32 points, (N, 3) uint8 colours and optional
    (N, 3) float32 normals (``nx ny nz``, as MeshLab and Open3D read them).

    Written to a temporary file and renamed, so a reader never sees half a cloud.
    """
    path = Path(path)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(points), dtype=fields)
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
        if normals is not None:
            vertex[f"n{axis}"] = normals[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colors[:, i]
    kinds = {"<f4": "float", "u1": "uchar"}
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\n"
              + "".join(f"property {kinds[kind]} {name}\n" for name, kind in fields)
              + "end_header\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as file:
            file.write(header.encode("ascii"))
            file.write(vertex.tobytes())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a binary little-endian PLY written by :func:`write_ply`."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY files are read")
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    kinds = {"float": "<f4", "uchar": "u1"}
    fields = [(line.split()[2], kinds[line.split()[1]]) for line in header
              if line.startswith("property")]
    vertex = np.frombuffer(data, dtype=fields, count=count, offset=end + len("end_header\n"))
    return {name: vertex[name] for name, _ in fields}
