"""Files written whole or not at all, and the clear error of a full disk.

A write goes to a temporary file ``.<name>.tmp<pid>`` in the target's folder, is flushed to disk,
and replaces the target with ``os.replace`` (atomic on POSIX and Windows); the folder is synced so
that the rename survives a power cut. A crash leaves the old file or the new one, never half of
one — at worst a temporary, which :func:`remove_stale_temporaries` deletes on the next run.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
from pathlib import Path
from typing import Iterator

# No space left, a file-size limit (ulimit -f: EFBIG), a disk quota.
_DISK_FULL = {errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC)}
_TEMPORARY = re.compile(r"^\..+\.tmp(\d+)$")


class DiskFullError(OSError):
    """A file could not be written for lack of space; the message names the file."""


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator:
    """``with atomic_write(path, "w") as file:`` — the file replaces ``path`` only when the block
    completes; on any error the target is left as it was and the temporary is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    text = {} if "b" in mode else {"newline": "", "encoding": "utf-8"}
    try:
        with open(tmp, mode, **text) as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except OSError as error:
        if error.errno in _DISK_FULL:
            raise DiskFullError(error.errno, f"cannot write {path}: the disk is full "
                                f"({error.strerror})") from error
        raise
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)


def remove_stale_temporaries(directory: str | Path) -> list[Path]:
    """Delete the temporaries that killed writers left in ``directory`` (not this process's)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for p in directory.iterdir()
             if (m := _TEMPORARY.match(p.name)) and int(m.group(1)) != os.getpid()]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def fsync_dir(directory: Path) -> None:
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
