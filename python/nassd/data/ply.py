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


def _binary_header(path: str | Path) -> tuple[bytes, list[str], int]:
    """A binary little-endian PLY's bytes, its header lines and where the header ends."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY files are read")
    return data, header, end


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a binary little-endian PLY written by :func:`write_ply`."""
    data, header, end = _binary_header(path)
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    kinds = {"float": "<f4", "uchar": "u1"}
    fields = [(line.split()[2], kinds[line.split()[1]]) for line in header
              if line.startswith("property")]
    vertex = np.frombuffer(data, dtype=fields, count=count, offset=end + len("end_header\n"))
    return {name: vertex[name] for name, _ in fields}


def read_mesh_ply(path: str | Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The vertex properties and the (M, 3) int64 triangles of a binary little-endian PLY mesh
    (as COLMAP's Poisson and Delaunay meshing write them: ``element vertex`` with float and
    uchar properties, then ``element face`` with one ``property list <count> <index>``)."""
    data, header, end = _binary_header(path)
    kinds = {"float": "<f4", "float32": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1",
             "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4"}
    elements: list[tuple[str, int, list[str]]] = []
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"]:
            elements[-1][2].append(line)
    offset, vertex, faces = end + len("end_header\n"), {}, np.zeros((0, 3), np.int64)
    for name, count, properties in elements:
        if name == "vertex":
            fields = [(p.split()[2], kinds[p.split()[1]]) for p in properties]
            array = np.frombuffer(data, dtype=fields, count=count, offset=offset)
            vertex = {field: array[field] for field, _ in fields}
        elif name == "face" and len(properties) == 1 and properties[0].split()[1] == "list":
            _, _, count_kind, index_kind, _ = properties[0].split()
            record = np.dtype([("n", kinds[count_kind]), ("v", kinds[index_kind], 3)])
            array = np.frombuffer(data, dtype=record, count=count, offset=offset)
            if count and (array["n"] != 3).any():
                raise ValueError(f"{path}: only triangle meshes are read")
            faces = array["v"].astype(np.int64)
        else:
            raise ValueError(f"{path}: cannot read the PLY element {name!r}")
        offset += array.nbytes
    return vertex, faces
