"""Helpers for tests that run the real `tdsg` CLI as a subprocess and check how it fails."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m tdsg_ros.cli ARGS` in the repository root, output captured."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", TDSG_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "tdsg_ros.cli", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def error_line(proc: subprocess.CompletedProcess, code: int, pattern: str) -> str:
    """Assert `proc` exited `code` with exactly one non-empty stderr line matching `pattern`."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    shown = f"exit {proc.returncode}\nstderr:\n{proc.stderr}\nstdout:\n{proc.stdout[-2000:]}"
    assert proc.returncode == code, shown
    assert "Traceback" not in proc.stderr, shown
    assert len(lines) == 1, shown
    assert re.search(pattern, lines[0]), f"{pattern!r} not in {lines[0]!r}"
    return lines[0]


@contextlib.contextmanager
def read_only_dir(path: Path) -> Iterator[Path]:
    """A directory nobody may create files in, root included (chattr +i as root, else mode 0555).

    Skips the test when the machine offers neither (e.g. root without CAP_LINUX_IMMUTABLE).
    """
    import pytest

    path.mkdir(parents=True)
    if os.geteuid() == 0:
        undo = ["chattr", "-i", str(path)]
        if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode != 0:
            pytest.skip("cannot make a read-only directory as root here (chattr +i failed)")
    else:
        path.chmod(0o555)
        undo = ["chmod", "755", str(path)]
    try:
        yield path
    finally:
        subprocess.run(undo, capture_output=True)
