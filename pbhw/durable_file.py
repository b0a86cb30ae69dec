"""Durable file writes: a temporary file in the target's folder, fsync, then an atomic rename.

A reader (or a resumed run) sees either the old file or the complete new one, never a
half-written file, even if the process is killed mid-write; the folder is fsynced after the
rename, so the new name itself survives a power cut. The file gets the mode a plain ``open``
would give it (0666 less the umask), not the 0600 of a temporary file. Used for calibration
files, policy artifacts, training checkpoints and run manifests.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def write_durably(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Create ``path`` (and its folder) with the bytes ``write`` puts into the file it is
    given; atomic and fsynced. On any error the temporary file is removed and the old file,
    if any, is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)
    return path


def fsync_folder(folder: str | Path) -> None:
    """fsync a folder, making the renames and creations inside it durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask, read without changing it where Linux allows (``os.umask`` can only
    set it, and setting it races with other threads creating files)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_text_durably(path: str | Path, text: str) -> Path:
    """:func:`write_durably` of UTF-8 text."""
    data = text.encode()
    return write_durably(path, lambda f: f.write(data))
