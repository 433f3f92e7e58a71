"""Compact checkpoints: a training checkpoint split into a few compressed parts, and exported
weights-only models.

A job on a machine that returns at most a few files of bounded size (a cluster job's output,
a preemptible instance's upload) carries its run across as a *packed* checkpoint:
:func:`pack_checkpoint` turns one ``nassd train`` checkpoint into ``<name>.<i>of<n>.pt`` parts
of at most ``max_part_bytes``, and :func:`unpack_checkpoint` rebuilds the exact checkpoint
(``--resume`` then continues the run bit for bit: weights, optimizer moments, scheduler, RNG
and step). Lossless: every float tensor is stored as byte planes (all the first bytes of its
values, then all the second bytes, ...), which zlib compresses well because the sign and
exponent bytes of trained weights and Adam moments vary little; the rest is ``torch.save``.

Each part is itself a ``torch.save`` file written atomically (``checkpoint.save_atomic``),
loadable with ``weights_only=True``, and names its index, the part count and the SHA-256 of
the whole compressed stream, so a missing, foreign or damaged part is reported by name.

Sizes (full widths, fp32): stage 1 has 4.64 M parameters, so weights + Adam's two moments are
53.1 MiB before compression. Stage 2 adds the consistency module (7.85 M trainable parameters,
12.48 M in all): 47.6 MiB of weights + 59.9 MiB of moments, which no compression brings under
64 MiB, so a stage-2 run must finish inside one job (it starts from stage-1 weights).

:func:`export_model` writes the weights alone in bfloat16 or float16 with the configuration and
the commit that trained them (stage 1: 8.8 MiB) — a file ``nassd infer --checkpoint`` and
``nassd demo --pretrained`` read like any checkpoint.
"""

from __future__ import annotations

import hashlib
import io
import re
import zlib
from pathlib import Path
from typing import Optional

import torch

from nassd.training.checkpoint import CheckpointError, load_checkpoint, save_atomic, save_checkpoint

PART_FORMAT = "nassd-checkpoint-part"
MiB = 2 ** 20
_PART = re.compile(r"^(?P<name>.+)\.(?P<index>\d+)of(?P<count>\d+)\.pt$")
_PLANES = "__byte_planes__"
EXPORT_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}


def _to_planes(value):
    """Float tensors -> {_PLANES: (itemsize, N) uint8, shape, dtype}, recursively."""
    if isinstance(value, torch.Tensor) and value.is_floating_point():
        flat = value.detach().cpu().contiguous().reshape(-1)
        planes = flat.view(torch.uint8).reshape(-1, flat.element_size()).t().contiguous()
        return {_PLANES: planes, "shape": list(value.shape), "dtype": str(value.dtype)}
    if isinstance(value, dict):
        return {k: _to_planes(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_planes(v) for v in value)
    return value


def _from_planes(value):
    if isinstance(value, dict) and _PLANES in value:
        dtype = getattr(torch, value["dtype"].removeprefix("torch."))
        return value[_PLANES].t().contiguous().view(dtype).reshape(value["shape"])
    if isinstance(value, dict):
        return {k: _from_planes(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_from_planes(v) for v in value)
    return value


def pack_checkpoint(src: str | Path, out_dir: str | Path, name: str = "checkpoint",
                    max_part_bytes: int = 15 * MiB, level: int = 6) -> list[Path]:
    """Write checkpoint ``src`` as ``out_dir/<name>.<i>of<n>.pt`` parts (old parts of that
    name are removed first). Returns the part files, in order."""
    if max_part_bytes < 64 * 1024:
        raise ValueError(f"max_part_bytes must be at least 64 KiB, got {max_part_bytes}")
    ckpt = load_checkpoint(src)
    buffer = io.BytesIO()
    torch.save(_to_planes(ckpt), buffer)
    blob = zlib.compress(buffer.getvalue(), level)
    digest = hashlib.sha256(blob).hexdigest()
    payload = max_part_bytes - 16 * 1024                  # room for each file's own framing
    chunks = [blob[i:i + payload] for i in range(0, len(blob), payload)] or [b""]
    out_dir = Path(out_dir)
    for old in find_parts(out_dir, name):
        old.unlink()
    paths = []
    for index, chunk in enumerate(chunks):
        part = {"format": PART_FORMAT, "index": index, "count": len(chunks), "sha256": digest,
                "step": int(ckpt["step"]),
                "data": torch.frombuffer(bytearray(chunk), dtype=torch.uint8)}
        paths.append(save_atomic(part, out_dir / f"{name}.{index}of{len(chunks)}.pt"))
    return paths


def find_parts(directory: str | Path, name: str = "checkpoint") -> list[Path]:
    """The ``<name>.<i>of<n>.pt`` files of a folder, by index."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [(int(m["index"]), p) for p in directory.iterdir()
             if (m := _PART.match(p.name)) and m["name"] == name]
    return [p for _, p in sorted(found)]


def unpack_checkpoint(parts_dir: str | Path, dest: str | Path,
                      name: str = "checkpoint") -> Path:
    """Rebuild the checkpoint packed under ``parts_dir`` into the file ``dest``."""
    parts = find_parts(parts_dir, name)
    if not parts:
        raise FileNotFoundError(f"{parts_dir}: no packed checkpoint parts {name}.<i>of<n>.pt")
    loaded = []
    for path in parts:
        try:
            part = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # torch raises many types for a damaged zip
            raise CheckpointError(f"checkpoint part {path} cannot be read — truncated or "
                                  f"corrupt? ({type(error).__name__})") from error
        if not isinstance(part, dict) or part.get("format") != PART_FORMAT:
            raise CheckpointError(f"{path} is not a packed nassd checkpoint part")
        loaded.append((path, part))
    count, digest = loaded[0][1]["count"], loaded[0][1]["sha256"]
    indices = [part["index"] for _, part in loaded]
    if indices != list(range(count)) or any(p["count"] != count for _, p in loaded):
        raise CheckpointError(f"{parts_dir}: packed checkpoint {name} needs parts 0..{count - 1}"
                              f" of {count}, found {indices}")
    foreign = [str(path) for path, part in loaded if part["sha256"] != digest]
    if foreign:
        raise CheckpointError(f"parts of another checkpoint mixed in: {', '.join(foreign)}")
    blob = b"".join(part["data"].numpy().tobytes() for _, part in loaded)
    if hashlib.sha256(blob).hexdigest() != digest:
        raise CheckpointError(f"{parts_dir}: packed checkpoint {name} fails its SHA-256 check "
                              "(a damaged part)")
    state = torch.load(io.BytesIO(zlib.decompress(blob)), map_location="cpu", weights_only=True)
    save_atomic(_from_planes(state), dest)
    return Path(dest)


def export_model(src: str | Path, dest: str | Path, dtype: str = "bf16",
                 commit: Optional[str] = None, max_bytes: Optional[int] = 16 * 10 ** 6) -> Path:
    """Write the model weights of checkpoint ``src`` alone, in ``dtype`` ("bf16", "fp16", or
    "fp32" for an exact copy, e.g. to start stage 2 from), with its configuration, step and
    ``commit``; refuses a file over ``max_bytes``."""
    if dtype not in EXPORT_DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(EXPORT_DTYPES)}, got {dtype!r}")
    ckpt = load_checkpoint(src)
    weights = {k: v.to(EXPORT_DTYPES[dtype]) if v.is_floating_point() else v
               for k, v in ckpt["model"].items()}
    model = {"config": ckpt["config"], "model": weights,
             "step": int(ckpt["step"]), "metric": ckpt.get("metric"), "commit": commit,
             "weights_dtype": dtype, "exported_from": Path(src).name}
    buffer = io.BytesIO()
    torch.save(model, buffer)
    if max_bytes is not None and buffer.tell() > max_bytes:
        raise ValueError(f"exported model of {src} is {buffer.tell() / 1e6:.1f} MB, over the "
                         f"{max_bytes / 1e6:.1f} MB limit (a stage-2 model is 25 MB in bf16)")
    return save_checkpoint(model, dest)
