"""Atomic file replacement: a kill leaves the old file or the new one, never a part of one."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["atomic_write"]


def atomic_write(path, write) -> None:
    """Fill a temporary sibling of ``path`` with ``write(tmp_path)``, flush it to disk, rename it over ``path``.

    The file gets the permissions of a newly created file under the process's umask, whatever the
    writer used (safetensors creates its files 0600).

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "note.txt"
        >>> atomic_write(p, lambda tmp: tmp.write_text("done"))
        >>> p.read_text(), sorted(x.name for x in p.parent.iterdir())
        ('done', ['note.txt'])
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
