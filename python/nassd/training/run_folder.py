"""The run folder of ``nassd train``: checked, created, and held by one run at a time.

Two runs writing one folder mix their rows in ``train_log.csv`` and overwrite each other's
``config.yaml`` and checkpoints. A run holds an exclusive ``flock`` on ``OUT/.lock`` for its
whole life, and the file names the holder (pid, host, start) for the error a second run gets.
The kernel drops a flock when its process ends, however it ends: a ``.lock`` left by a killed
run holds no lock and does not block the next one. POSIX only (``fcntl``); a flock is not
honoured across hosts on some network file systems.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
import time
from pathlib import Path
from typing import Iterator

from nassd.runtime.atomic import DiskFullError

LOCK_NAME = ".lock"


class RunFolderError(ValueError):
    """``--out-dir`` cannot hold this run: not a folder, not writable, full, or in use."""


@contextlib.contextmanager
def locked_run_folder(out_dir: str | Path) -> Iterator[Path]:
    """``with locked_run_folder(out):`` — ``out`` exists, is writable and is this process's
    until the block ends; :class:`RunFolderError` (one line) otherwise. A folder it created
    and left empty is removed at the end."""
    out = Path(out_dir)
    created = _create(out)
    try:
        fd = _acquire(out)
    except RunFolderError:
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    try:
        yield out
    finally:
        # Removed while still held: a run that opened the file before and locks it after
        # finds it removed (_acquire compares inodes) and takes the folder's new one, so two
        # runs never hold locks on two different files.
        with contextlib.suppress(OSError):
            os.unlink(out / LOCK_NAME)
        os.close(fd)
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()


def run_folder_error(out: Path, error: OSError) -> RunFolderError:
    """The one-line error of a file of the run folder that could not be written."""
    if isinstance(error, DiskFullError):
        reason = error.strerror  # names the file
    else:
        reason = f"cannot write {error.filename or out}: {error.strerror or error}"
    return RunFolderError(f"--out-dir {out}: {reason}")


def _create(out: Path) -> bool:
    """Make the folder; True if it did not exist."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out-dir {out} is a file, not a folder: name a folder for the "
                             "run (it is created if missing)")
    if out.is_dir():
        return False
    try:
        out.mkdir(parents=True)
    except FileExistsError:  # made meanwhile by another process
        return False
    except OSError as error:
        raise RunFolderError(f"--out-dir {out}: cannot create the folder "
                             f"({error.strerror or error})") from error
    return True


def _acquire(out: Path) -> int:
    path = out / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise RunFolderError(f"--out-dir {out} is not writable ({error.strerror or error}): "
                                 "choose a folder this user can write") from error
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise RunFolderError(
                f"--out-dir {out} is in use by another training run ({holder}): two runs in "
                "one folder would mix their logs and checkpoints; wait for it to end or choose "
                "another --out-dir") from None
        # The previous holder removes the file before it unlocks: a lock won on a removed file
        # guards nothing, so take the folder's current one instead.
        try:
            current = os.stat(path)
        except FileNotFoundError:
            current = None
        opened = os.fstat(fd)
        if current is not None and (current.st_ino, current.st_dev) == (opened.st_ino,
                                                                         opened.st_dev):
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, (f"pid {os.getpid()} on {socket.gethostname()}, started "
                      f"{time.strftime('%Y-%m-%d %H:%M:%S %z')}\n").encode())
    except OSError as error:
        os.close(fd)
        full = error.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
        raise RunFolderError(f"--out-dir {out}: cannot write {path}"
                             f"{': the disk is full' if full else ''} "
                             f"({error.strerror or error})") from error
    return fd


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 256, 0).decode(errors="replace").strip()
    except OSError:
        text = ""
    return text or "its pid is not written yet"
