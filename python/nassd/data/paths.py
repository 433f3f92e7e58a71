"""The path rule: a name read from a file (a scene list, a COLMAP model's image names) stays
inside the folder it is relative to.

A scene list naming ``../victim/scene`` or ``/etc`` would otherwise make a reader read, and
``nassd prepare-normals`` or ``nassd reconstruct`` write, outside the folder the user named.
The check is on the name as written (``..`` components and absolute paths), not on where
symbolic links point: a data set whose scene folders are links to another disk is common and
stays readable.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePath

from nassd.data.io import PathLike


def path_under(root: PathLike, name: str | PurePath, where: str) -> Path:
    """``root / name``, refusing a ``name`` that leaves ``root``.

    Args:
        root: the folder ``name`` is relative to.
        name: a relative path as read from a file.
        where: the file (and line) it was read from, for the error.
    Raises:
        ValueError naming ``where`` and the entry, for an absolute name or one whose ``..``
        components lead out of ``root``.
    """
    text = str(name)
    normal = os.path.normpath(text)
    if PurePath(text).is_absolute() or normal == ".." or normal.startswith(".." + os.sep):
        raise ValueError(f"{where}: entry {text!r} leaves {root}: names must be relative paths "
                         "inside it (no absolute path, no '..' out of it)")
    return Path(root) / normal


def read_name_list(list_file: PathLike, root: PathLike | None = None) -> list[Path]:
    """The entries of a list file (one name a line, blank lines skipped) as paths under
    ``root`` (default: the list file's folder), each checked by :func:`path_under`."""
    list_file = Path(list_file)
    root = list_file.parent if root is None else Path(root)
    return [path_under(root, line.strip(), f"{list_file}:{number}")
            for number, line in enumerate(list_file.read_text().splitlines(), start=1)
            if line.strip()]
