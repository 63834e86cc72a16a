"""Files that readers may open at any moment: written whole or not at all."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object], fsync: bool = True) -> Path:
    """Call ``write(file)`` on a temp file beside ``path``, fsync it, then rename it onto ``path``.

    Readers see either the old file or the whole new one, never a partial one. ``fsync=False``
    keeps that promise against a killed process, not against a power loss, and is cheaper.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
            file.flush()
            if fsync:
                os.fsync(file.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    if fsync:
        _fsync_dir(path.parent)  # make the rename itself durable
    return path


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data: Any, fsync: bool = True) -> None:
    """Write ``data`` as JSON atomically (see :func:`atomic_write`)."""
    text = json.dumps(data, indent=2).encode()
    atomic_write(path, lambda file: file.write(text), fsync=fsync)


def read_json(path: Path) -> Any:
    """The JSON in ``path``, or None if there is no such file or it is not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
