"""Mixed precision: the autocast region and gradient scaler of ``--amp none|bf16|fp16``."""

from __future__ import annotations

import contextlib

import torch

_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def autocast(device: torch.device, amp: str):
    """An autocast region in ``amp``'s dtype on ``device`` (a no-op context for ``"none"``)."""
    if amp == "none":
        return contextlib.nullcontext()
    if amp not in _DTYPES:
        raise ValueError(f"--amp must be none, bf16 or fp16, got {amp!r}")
    return torch.autocast(device.type, dtype=_DTYPES[amp])


def grad_scaler(device: torch.device, amp: str):
    """A GradScaler for fp16 (its gradients underflow without one), else None."""
    if amp != "fp16":
        return None
    return torch.amp.GradScaler(device.type)
