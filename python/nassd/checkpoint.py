"""Checkpoints: atomic writes, rotation (last K + best), RNG state, and models rebuilt from them.

A checkpoint is a dict saved with ``torch.save``::

    format: "nassd-checkpoint", version: 1
    config: the TrainConfig as a plain dict (config.py) — enough to rebuild the model
    model: state dict of the NASModel (not of a DDP wrapper)
    step, optimizer, scheduler, scaler (fp16), rng, metric (the value "best" is judged by)

It holds only tensors and plain Python values, so it loads with ``weights_only=True``.
A write goes to a temporary file in the same folder, is flushed to disk, and replaces the target
with ``os.replace``: a crash leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import os
import random
import re
from pathlib import Path
from typing import Optional

import numpy as np
import torch

FORMAT = "nassd-checkpoint"
VERSION = 1
_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be used (unreadable, corrupt or not a nassd checkpoint)."""


def save_atomic(obj, path: str | Path) -> Path:
    """``torch.save(obj, path)`` through a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as file:
            torch.save(obj, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)
    return path


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read and check a checkpoint; errors name the file and what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many types for a damaged zip/pickle
        raise CheckpointError(f"checkpoint {path} cannot be read — truncated or corrupt? "
                              f"({type(error).__name__}: {str(error).splitlines()[0][:200]})"
                              ) from error
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a nassd checkpoint "
                              f"(no format: {FORMAT!r} entry)")
    if ckpt.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {ckpt.get('version')}, "
                              f"this nassd reads version {VERSION}")
    for key in ("config", "model", "step"):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path} lacks its {key!r} entry")
    return ckpt


def capture_rng_state() -> dict:
    """The states of Python's, NumPy's and torch's (CPU and CUDA) generators, as tensors."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": random.getstate(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict) -> None:
    """Undo :func:`capture_rng_state`."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class CheckpointManager:
    """Writes ``step_NNNNNNNN.pt`` files into a folder, keeping the last ``keep_last`` of them,
    and ``best.pt``, the checkpoint with the lowest ``metric`` so far."""

    def __init__(self, directory: str | Path, keep_last: int = 3):
        self.directory = Path(directory)
        self.keep_last = keep_last
        best = self.directory / "best.pt"
        self.best_metric = float("inf")
        if best.is_file():
            try:
                self.best_metric = float(load_checkpoint(best).get("metric", float("inf")))
            except CheckpointError:
                pass  # a damaged best.pt is replaced by the next checkpoint

    def save(self, state: dict, step: int, metric: Optional[float] = None) -> Path:
        state = {"format": FORMAT, "version": VERSION, "step": step, "metric": metric, **state}
        path = save_atomic(state, self.directory / f"step_{step:08d}.pt")
        if metric is not None and metric < self.best_metric:
            self.best_metric = metric
            save_atomic(state, self.directory / "best.pt")
        for old in step_checkpoints(self.directory)[:-self.keep_last]:
            old.unlink(missing_ok=True)
        return path


def step_checkpoints(directory: str | Path) -> list[Path]:
    """The ``step_*.pt`` files of a folder, oldest step first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _STEP_FILE.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | Path) -> Optional[Path]:
    """The newest ``step_*.pt`` of a folder, or None."""
    files = step_checkpoints(directory)
    return files[-1] if files else None


def model_from_checkpoint(ckpt: dict, ops: str = "fused", checkpoint_activations: bool = False,
                          path: str | Path = "checkpoint"):
    """The NASModel a checkpoint describes, with its weights loaded, in eval mode."""
    from .config import config_from_dict
    from .models import NASModel

    config = config_from_dict(ckpt["config"], f"{path}: config")
    model = NASModel.build(**config.model.build_kwargs(), ops=ops,
                           checkpoint=checkpoint_activations)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as error:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the model of its own "
                              f"config ({str(error).splitlines()[0]})") from error
    return model.eval(), config


def _fsync_dir(directory: Path) -> None:
    # The rename is durable only once the folder's entry is on disk (POSIX); best effort
    # elsewhere (Windows cannot open a folder).
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
