"""What the commands say about figures before any is drawn: the file formats, the
``--figure-format`` option, and a figure's title. Free of matplotlib, so that the CLI starts
without it (figures.py imports it; a command loads figures.py only when it draws)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

FORMATS = ("png", "pdf", "svg")


def add_format_option(parser) -> None:
    parser.add_argument("--figure-format", choices=FORMATS, default="png",
                        help="file format of the figures (default png; pdf or svg for papers)")


def figure_caption(checkpoint=None, step: Optional[int] = None,
                   sample: Optional[str] = None) -> Optional[str]:
    """A figure's title saying what it shows, e.g. "model best.pt (step 2000) | sample
    scene_00003, frame 0001" (the checkpoint's file name); None when nothing is known."""
    parts = []
    if checkpoint is not None:
        parts.append(f"model {Path(checkpoint).name}"
                     + ("" if step is None else f" (step {int(step)})"))
    if sample:
        parts.append(f"sample {sample}")
    return " | ".join(parts) or None
