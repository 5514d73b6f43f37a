"""Atomic file replacement: the one way bento-lfd writes a file that others read.

A reader (the daemon at start-up, a second process, the next run after a power cut) sees
either the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from pathlib import Path

__all__ = ["write_atomic"]

NEW_FILE_MODE = 0o644


def write_atomic(path: str | os.PathLike[str], data: bytes | str) -> None:
    """Replace ``path`` with ``data`` (a ``str`` is written as UTF-8, byte for byte).

    The data goes to a temporary file in the same directory (so that the rename stays within
    one filesystem), is fsynced, renamed over ``path`` and the directory is fsynced, making
    the rename itself durable. A replaced file keeps its permissions; a new one gets 0644.
    On any failure the temporary file is removed, ``path`` is left as it was and the error
    propagates.
    """
    p = Path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    directory = p.parent
    try:
        mode = stat.S_IMODE(os.stat(p).st_mode)
    except OSError:
        mode = NEW_FILE_MODE
    fd, tmp_name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp_name, mode)
        os.replace(tmp_name, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    _fsync_directory(directory)


def _fsync_directory(directory: Path) -> None:
    # Not possible on Windows; some filesystems refuse it (EINVAL, ENOTSUP), which is no
    # reason to fail a write that has already replaced the file.
    if os.name != "posix":
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno not in (errno.EINVAL, errno.ENOTSUP):
            raise
    finally:
        os.close(fd)
