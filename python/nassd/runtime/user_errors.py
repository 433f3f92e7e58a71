"""Failures a user can fix, as one line: an error raised in a DataLoader worker, an output
folder that cannot be written, a model input too large for the memory.

The command line prints ``one_line(error)`` for its user errors (cli.py).
"""

from __future__ import annotations

import contextlib
import re
import tempfile
from pathlib import Path
from typing import Iterator

import torch

# The last line of a formatted traceback that names the exception: "ValueError: message" or
# "nassd.training.checkpoint.CheckpointError: message" (frames and source lines are indented).
_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*: ", re.MULTILINE)
_WORKER = re.compile(r"^Caught \w+ (in DataLoader worker process \d+)\.\nOriginal Traceback")


class InputTooLargeError(ValueError):
    """The model ran out of memory on an input: a smaller input size would fit."""


def one_line(error: BaseException) -> str:
    """The message of ``error``; for one re-raised from a DataLoader worker (whose message is
    the worker's whole traceback) the original exception's message and the worker."""
    text = str(error)
    worker = _WORKER.match(text)
    if worker is None:
        return text
    last = list(_EXCEPTION_LINE.finditer(text))
    if not last:
        return text
    message = text[last[-1].end():].strip()
    return f"{message} ({worker.group(1)})"


def writable_dir(path: Path, flag: str = "--out-dir") -> Path:
    """Create the output folder ``path`` and check that it takes files, before any work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{flag} {path} is a file, not a folder: give a folder to "
                                 "write the outputs into")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as error:
        raise ValueError(f"{flag} {path}: cannot write there "
                         f"({error.strerror or type(error).__name__})") from error
    return path


def _is_out_of_memory(error: BaseException) -> bool:
    if isinstance(error, (MemoryError, torch.OutOfMemoryError)):
        return True
    # The CPU allocator raises a plain RuntimeError.
    return isinstance(error, RuntimeError) and "can't allocate memory" in str(error)


@contextlib.contextmanager
def smaller_size_on_out_of_memory(what: str) -> Iterator[None]:
    """Turn running out of memory inside the block into :class:`InputTooLargeError`, which
    suggests ``--size``; ``what`` says which input (e.g. "a 4000x6000 image")."""
    try:
        yield
    except (MemoryError, RuntimeError) as error:
        if not _is_out_of_memory(error):
            raise
        reason = (str(error).splitlines() or [type(error).__name__])[0][:200]
        raise InputTooLargeError(f"out of memory running the model on {what} ({reason}); "
                                 "give a smaller --size HxW (multiples of 4)") from error
