"""Atomic file replacement: a kill leaves the old file or the new one, never a part of one."""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

__all__ = ["atomic_write", "WriteError"]

# How writers that are not Python's own file objects report a full disk: safetensors (a Rust
# io::Error) and torch.save (its zip writer) raise their own exception types, not OSError.
_FULL_DISK_TEXT = ("No space left on device", "StorageFull", "file write failed", "Disk quota exceeded")


class WriteError(OSError):
    """A file that could not be written; its message names the file and the reason."""


def _write_error(path: Path, err: BaseException) -> WriteError | None:
    """The :class:`WriteError` for ``err`` raised while writing ``path``, or None for an error that
    is not about writing (a bug of the writer stays itself)."""
    if isinstance(err, WriteError):
        return err
    if isinstance(err, OSError):
        reason = os.strerror(err.errno) if err.errno else str(err)
        return WriteError(err.errno, f"cannot write {path}: {reason}")
    full = any(t in str(err) for t in _FULL_DISK_TEXT)
    try:
        full = full or shutil.disk_usage(path.parent).free < (1 << 20)
    except OSError:
        pass
    if full:
        return WriteError(errno.ENOSPC, f"cannot write {path}: no space left on device")
    return None


def atomic_write(path, write) -> None:
    """Fill a temporary sibling of ``path`` with ``write(tmp_path)``, flush it to disk, rename it over ``path``.

    The file gets the permissions of a newly created file under the process's umask, whatever the
    writer used (safetensors creates its files 0600). When anything fails, the temporary is removed
    and ``path`` keeps its old content (or stays absent); a failure to write (a full disk, a
    read-only folder) is a :class:`WriteError` that names ``path``.

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "note.txt"
        >>> atomic_write(p, lambda tmp: tmp.write_text("done"))
        >>> p.read_text(), sorted(x.name for x in p.parent.iterdir())
        ('done', ['note.txt'])
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        failure = _write_error(path, err) if isinstance(err, Exception) else None
        if failure is None:
            raise
        raise failure from None
