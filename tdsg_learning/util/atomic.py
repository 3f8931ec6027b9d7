"""Atomic file writes: a unique temp file beside the target, fsynced, then `os.replace`.

Readers (and a process killed mid-write) see the old file or the new one, never
half of one. `replace` fsyncs the temp file before the rename and the directory after it: without
the first, a power loss soon after a checkpoint can leave the new name on an empty or partial file
(the rename reaches the disk before the data); without the second, the rename itself can be lost.
A process killed between `tmp_beside` and the rename leaves its `.NAME.*.tmp`; the trainer sweeps
those of a run directory when it starts (`rundir.sweep_temps`). Kept free of torch so the CLI,
the bench runner and the ROS side can use it without paying for the import.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def tmp_beside(path: Path) -> Path:
    """A new, unique, empty file in `path`'s directory (same filesystem, so the rename is atomic).

    Mode 0644 like every other output (mkstemp creates 0600, which the rename would keep).
    """
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
    finally:
        os.close(fd)
    return Path(name)


def fsync_path(path: Path) -> None:
    """Flush a file's (or a directory's) data to the disk, whoever wrote it."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def replace(tmp: Path, path: Path) -> None:
    """`os.replace(tmp, path)` that survives a power loss: tmp's data on disk first, the rename after.

    `tmp` may be a file or a directory (a snapshot built beside its target)."""
    tmp, path = Path(tmp), Path(path)
    if tmp.is_dir():
        for f in tmp.iterdir():
            if f.is_file():
                fsync_path(f)
    fsync_path(tmp)
    os.replace(tmp, path)
    fsync_path(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_beside(path)
    try:
        tmp.write_bytes(data)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are for everyone to read
        replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, obj: Any, sort_keys: bool = True) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=sort_keys) + "\n").encode())
