"""Atomic file writes (temp file in the same directory, fsync, rename), with no import beyond the standard library:
the router process, the recorder and the secrets writer use it as well as the run directory."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write(path: Path, data: bytes | str, mode: int = 0o644, fsync: bool = True) -> None:
    """Temp file, (fsync,) rename: readers see the old content or the new, never a torn file. Without
    fsync it is still atomic against a crash of the process, not against a power loss."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
