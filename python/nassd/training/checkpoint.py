"""Checkpoints: atomic writes, checksums, rotation (last K + best), RNG state, models from them.

A checkpoint is a dict saved with ``torch.save``::

    format: "nassd-checkpoint", version: 2
    config: the TrainConfig as a plain dict (training/config.py) — enough to rebuild the model
    model: state dict of the NASModel (not of a DDP wrapper)
    step, optimizer, scheduler, scaler (fp16), rng, metric (the value "best" is judged by)
    checksum: SHA-256 of every other entry, tensors by their bytes (:func:`state_checksum`)

It holds only tensors and plain Python values, so it loads with ``weights_only=True``.
Writes are atomic (runtime/atomic.py): a crash leaves either the old file or the new one, never half of
one. The checksum catches what the file format does not: bytes changed on the disk or in a copy
load as other weights without it. Version 1 files (written before checksums) cannot be
verified: they are refused unless the environment variable :data:`TRUST_UNVERIFIED` is ``1``,
and then load with a warning (a resumed run writes version 2). A file that carries a checksum
is verified whatever its version says.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import re
import warnings
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from nassd.runtime.atomic import DiskFullError, atomic_write, remove_stale_temporaries

FORMAT = "nassd-checkpoint"
VERSION = 2
_READABLE_VERSIONS = (1, 2)
_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")
# The opt-in to load version-1 checkpoints, which have no checksum.
TRUST_UNVERIFIED = "NASSD_TRUST_UNVERIFIED_CHECKPOINTS"


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be used (unreadable, corrupt or not a nassd checkpoint)."""


def save_atomic(obj, path: str | Path) -> Path:
    """``torch.save(obj, path)`` through a temporary file and ``os.replace`` (runtime/atomic.py)."""
    path = Path(path)
    # Serialised in memory first: torch.save reports a failed write as a RuntimeError of its zip
    # writer, hiding the OSError (and its errno) that says the disk is full.
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    try:
        with atomic_write(path, "wb") as file:
            file.write(buffer.getbuffer())
    except DiskFullError as error:
        raise CheckpointError(f"checkpoint not saved: {error.strerror}; the files already "
                              "there are kept") from error
    return path


def save_checkpoint(state: dict, path: str | Path) -> Path:
    """Write ``state`` as a checkpoint of the current format: ``format`` and ``version`` stamped,
    ``checksum`` computed over the rest, the file written atomically."""
    state = {**state, "format": FORMAT, "version": VERSION}
    state["checksum"] = state_checksum(state)
    return save_atomic(state, path)


def state_checksum(state: dict) -> str:
    """SHA-256 over a checkpoint's entries but ``checksum``: keys, plain values by ``repr``,
    tensors by dtype, shape and bytes."""
    digest = hashlib.sha256()
    _digest(digest, {k: v for k, v in state.items() if k != "checksum"})
    return digest.hexdigest()


def _digest(digest, value) -> None:
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous().reshape(-1)
        digest.update(f"T{t.dtype}{tuple(value.shape)}".encode())
        digest.update(memoryview(t.view(torch.uint8).numpy()))
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}".encode())
        for key, item in value.items():
            _digest(digest, key)
            _digest(digest, item)
    elif isinstance(value, (list, tuple)):
        digest.update(f"L{len(value)}".encode())
        for item in value:
            _digest(digest, item)
    else:
        digest.update(f"V{value!r}".encode())


# The reason in torch.load's refusal of a pickled object under weights_only=True.
# Its first sentence: what was refused ("Unsupported global: GLOBAL x.y was not an allowed
# global by default"), without the advice on allowing it that follows. Bytes that are no pickle
# at all give an empty reason or "Unsupported operand N": those files are damaged, not refused.
_WEIGHTS_ONLY_REASON = re.compile(
    r"WeightsUnpickler error: (?!\s*$)(?!Unsupported operand)(.*?)(?:\.\s|\.?$)", re.MULTILINE)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read and check a checkpoint; errors name the file and what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes): a write that never "
                              "finished, or a damaged copy")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many types for a damaged zip/pickle
        refused = _WEIGHTS_ONLY_REASON.search(str(error))
        if refused is not None:
            # torch's message starts with advice to load with weights_only=False, which runs
            # the file's code; the reason is further down.
            raise CheckpointError(
                f"checkpoint {path} holds objects other than tensors and plain values, which "
                f"are not loaded (they could run code): {refused.group(1)[:200]}") from error
        first = (str(error).splitlines() or [""])[0][:200]
        raise CheckpointError(f"checkpoint {path} cannot be read — truncated or corrupt? "
                              f"({type(error).__name__}: {first})") from error
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a nassd checkpoint "
                              f"(no format: {FORMAT!r} entry)")
    if ckpt.get("version") not in _READABLE_VERSIONS:
        raise CheckpointError(f"checkpoint {path} has format version {ckpt.get('version')}, "
                              f"this nassd reads versions "
                              f"{', '.join(map(str, _READABLE_VERSIONS))}")
    for key in ("config", "model", "step") + (("checksum",) if ckpt["version"] >= 2 else ()):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path} lacks its {key!r} entry")
    if "checksum" in ckpt:
        if state_checksum(ckpt) != ckpt["checksum"]:
            raise CheckpointError(f"checkpoint {path} is damaged: its contents do not match the "
                                  "checksum stored when it was written (bytes changed on the "
                                  "disk or in a copy)")
    else:
        _check_unverified(path)
    step = ckpt["step"]
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise CheckpointError(f"checkpoint {path} has step {step!r}: expected an integer >= 0 "
                              "(the optimizer steps it was trained for)")
    return ckpt


def _check_unverified(path: Path) -> None:
    """A version-1 checkpoint: no checksum says whether its bytes are the ones written."""
    message = (f"checkpoint {path} has format version 1, written without a checksum: changed "
               "bytes in it would load as other weights")
    if os.environ.get(TRUST_UNVERIFIED) != "1":
        raise CheckpointError(f"{message}; if you trust the file, set {TRUST_UNVERIFIED}=1 to "
                              "load it (a resumed run then writes checksummed checkpoints)")
    warnings.warn(f"{message}; loading it unverified ({TRUST_UNVERIFIED}=1)", stacklevel=3)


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
    and ``best.pt``, the checkpoint with the lowest ``metric`` so far — until a checkpoint with a
    metric is saved, the newest one, so that any run that saved a checkpoint has the ``best.pt``
    that the next commands (stage 2, evaluate, viz) name."""

    def __init__(self, directory: str | Path, keep_last: int = 3):
        self.directory = Path(directory)
        self.keep_last = keep_last
        remove_stale_temporaries(self.directory)
        best = self.directory / "best.pt"
        self.best_metric = float("inf")
        if best.is_file():
            try:
                metric = load_checkpoint(best).get("metric")
            except CheckpointError as error:
                warnings.warn(f"{error}; the next checkpoint replaces it", stacklevel=2)
            else:
                self.best_metric = float("inf") if metric is None else float(metric)

    def save(self, state: dict, step: int, metric: Optional[float] = None) -> Path:
        state = {"step": step, "metric": metric, **state}
        path = save_checkpoint(state, self.directory / f"step_{step:08d}.pt")
        if self.best_metric == float("inf") or (metric is not None and metric < self.best_metric):
            self.best_metric = float("inf") if metric is None else metric
            save_checkpoint(state, self.directory / "best.pt")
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


def newest_intact_checkpoint(directory: str | Path) -> tuple[Path, dict]:
    """The newest ``step_*.pt`` of a folder that loads and passes its checksum, with its
    contents; each newer damaged one is reported in a warning. Raises ``FileNotFoundError`` if
    the folder has none, :class:`CheckpointError` (naming each) if none is intact."""
    files = step_checkpoints(directory)
    if not files:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    damaged = []
    for path in reversed(files):
        try:
            ckpt = load_checkpoint(path)
        except CheckpointError as error:
            damaged.append(str(error))
            continue
        for message in damaged:
            warnings.warn(f"{message}; falling back to {path.name}, the newest intact one",
                          stacklevel=2)
        return path, ckpt
    raise CheckpointError(f"no intact checkpoint in {directory}: " + "; ".join(damaged))


def model_from_checkpoint(ckpt: dict, ops: str = "fused", checkpoint_activations: bool = False,
                          path: str | Path = "checkpoint", num_planes: Optional[int] = None):
    """The NASModel a checkpoint describes, with its weights loaded, in eval mode.

    ``num_planes`` sweeps another number of depth planes D than the model was trained with. No
    weight depends on D (the 3D convolutions slide along it, soft-argmin sums over it), so the
    same weights run. Plane k sits at depth mindepth D / k (k = 0..D-1, plane 0 at infinity):
    a larger D keeps the nearest plane near mindepth, moves the farthest finite one out to
    mindepth D and makes the step in inverse depth, 1 / (mindepth D), finer.
    """
    from nassd.training.config import config_from_dict
    from nassd.models import NASModel

    config_dict = ckpt["config"]
    if num_planes is not None:
        config_dict = {**config_dict, "model": {**config_dict["model"], "num_planes": num_planes}}
    config = config_from_dict(config_dict, f"{path}: config")
    model = NASModel.build(**config.model.build_kwargs(), ops=ops,
                           checkpoint=checkpoint_activations)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as error:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the model of its own "
                              f"config ({str(error).splitlines()[0]})") from error
    bad = nonfinite_entry(model.state_dict())
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} holds non-finite weights ({bad}): the run "
                              "that wrote it diverged; use an earlier checkpoint")
    return model.eval(), config


def nonfinite_entry(state_dict: dict) -> Optional[str]:
    """The name of the first floating-point tensor of a state dict holding NaN or inf, or None."""
    for name, value in state_dict.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            return name
    return None
