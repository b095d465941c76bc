"""File rules every writer and checker shares: whole-file and in-file hashes, atomic writes.

Standard library only (the lowest layer, like ``errors``).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import IO, Callable


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 4 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def arrays_sha256(*arrays) -> bytes:
    """sha256 digest of arrays' dtypes, shapes and C-order bytes: the checksum a cache file keeps
    beside its arrays (numpy-like objects: ``dtype.str``, ``shape``, ``tobytes()``)."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.digest()


def write_atomic(path: str | os.PathLike, write: Callable[[IO], None], *, text: bool = False
                 ) -> Path:
    """Write ``path`` so that a reader sees the old file or the whole new one, never a part.

    ``write(f)`` fills a temporary file in the same folder (binary, or text in UTF-8 with
    ``text``); it is flushed, fsynced, given the permissions an ordinary new file gets (umask),
    and renamed over ``path``. On any error the temporary file is removed and ``path`` is as it
    was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.absolute().parent)
    try:
        with os.fdopen(fd, "w" if text else "wb", **({"encoding": "utf-8"} if text else {})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path
