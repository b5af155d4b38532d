"""Files that appear whole or not at all: the one atomic-write helper of the package.

Checkpoints, actors, configs, dataset metadata and evaluation caches are written through
:func:`atomic_write`: a temporary file beside the target, the data synced to disk, then
``os.replace`` (atomic on POSIX), so a reader (or a process resuming after ``kill -9``) sees the old
file or the new one, never a torn one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write", "fsync_dir"]

FILE_MODE = 0o644  # what open() gives under the usual umask 022 (mkstemp alone makes 0600)


def fsync_dir(path: str | os.PathLike) -> None:
    """Sync a folder's entry list to disk (makes a rename in it durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[str], object], *, durable: bool = True) -> Path:
    """Write ``path`` by calling ``write(tmp)`` on a temporary file in its folder, then replacing.

    ``durable``: fsync the file before the rename and the folder after it (survives a power cut,
    not only a killed process). The temporary file is removed if ``write`` raises. Returns ``path``.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> p = Path(tempfile.mkdtemp()) / "sub" / "meta.json"
        >>> _ = atomic_write(p, lambda tmp: Path(tmp).write_text(json.dumps({"n": 1})))
        >>> json.loads(p.read_text()), sorted(x.name for x in p.parent.iterdir())
        ({'n': 1}, ['meta.json'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        os.chmod(tmp, FILE_MODE)
        write(tmp)
        if durable:
            with open(tmp, "rb") as f:  # the data on disk before the rename makes it visible
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    if durable:
        fsync_dir(path.parent)
    return path
