"""One writer per run directory: an `fcntl.flock` on RUN/.lock, held while training writes RUN.

Two `tdsg train` (or a train and a `--resume`) into one `--out` used to interleave: the second
took the first's unfinished start for a crashed one and deleted its config, metrics and tb/. Now
the second is refused with one line naming the holder's PID. flock locks belong to an open file
description, so the kernel drops them when the holder dies (SIGKILL included): a killed run's
lock file is stale but never blocks. The PID written into the file only names the holder in the
refusal; the lock itself decides.

Re-entrant within one thread (the CLI holds the lock around its map copy and the trainer takes
it again); another thread or process is refused. Under data-parallel training rank 0 alone holds
it (the others share its run directory by design) and every rank learns of a refusal.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import inspect
import os
import socket
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

LOCK = ".lock"  # RUN/.lock
_RETRIES = 20  # attempts when a releasing holder removes the (empty) directory under us

F = TypeVar("F", bound=Callable[..., Any])


class RunLocked(OSError):
    """Another process (or thread) holds the run directory's lock. An OSError: bad input, exit 2."""


@dataclass
class _Held:
    fd: int
    count: int  # re-entries by the owning thread
    created: bool  # this holder created the directory (removed again if nothing was written)


_held: dict[tuple[str, int], _Held] = {}
_guard = threading.Lock()


def _key(run_dir: Path) -> tuple[str, int]:
    return (os.path.realpath(run_dir), threading.get_ident())


def _holder(path: Path) -> str:
    try:
        text = path.read_text().strip()
    except OSError:
        text = ""
    pid, _, host = text.partition(" ")
    if not pid:
        return "a process that has not written its PID yet"
    return f"PID {pid}" + (f" on {host}" if host and host != socket.gethostname() else "")


def _open_locked(run_dir: Path) -> tuple[int, bool]:
    """Create RUN if needed, open and flock RUN/.lock; (fd, created RUN). RunLocked if held."""
    if run_dir.exists() and not run_dir.is_dir():
        raise FileExistsError(f"{run_dir}: exists and is not a directory; choose another --out")
    created = not run_dir.exists()
    path = run_dir / LOCK
    for _ in range(_RETRIES):
        run_dir.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except FileNotFoundError:  # a holder's release removed the empty directory in between
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise
            raise RunLocked(
                f"{run_dir}: another training process is writing this run directory "
                f"({_holder(path)}, lock {path}); wait for it to finish or use another --out"
            ) from None
        # The file we locked must still be the one at the path (a releasing holder unlinks it).
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
            return fd, created
        os.close(fd)
    raise RunLocked(f"{run_dir}: could not take the lock {path} (directory kept disappearing)")


def acquire(run_dir: str | Path) -> tuple[str, int]:
    """Take (or re-enter) RUN's lock for this thread; returns the key `release` takes."""
    run_dir = Path(run_dir)
    key = _key(run_dir)  # realpath resolves a directory that does not exist yet too
    with _guard:
        held = _held.get(key)
        if held is not None:
            held.count += 1
            return key
        fd, created = _open_locked(run_dir)
        _held[key] = _Held(fd, 1, created)
        return key


def release(key: tuple[str, int]) -> None:
    """Leave one level of the lock; the last one unlocks (and removes a directory left empty)."""
    with _guard:
        held = _held[key]
        held.count -= 1
        if held.count > 0:
            return
        del _held[key]
        run_dir = Path(key[0])
        try:
            # Nothing but the lock in a directory this holder created: the start failed before any
            # write (a bad config), so leave no trace. Unlinked while still locked: see _open_locked.
            if held.created and [p.name for p in run_dir.iterdir()] == [LOCK]:
                (run_dir / LOCK).unlink()
                with contextlib.suppress(OSError):
                    run_dir.rmdir()
        finally:
            os.close(held.fd)  # drops the flock


@contextlib.contextmanager
def hold(run_dir: str | Path, dist: Any = None) -> Iterator[None]:
    """Hold RUN's lock for the block. `dist`: a DistContext; rank 0 locks, all ranks see a refusal."""
    if dist is None:
        key = acquire(run_dir)
    else:  # on_main raises rank 0's error on rank 0 and PeerFailed on the others
        key = dist.on_main(functools.partial(acquire, run_dir))
    try:
        yield
    finally:
        if dist is None or dist.is_main:
            release(key)


def one_writer(fn: F) -> F:
    """Decorator: `fn(run_dir, ..., dist=None)` runs holding run_dir's lock (see `hold`)."""
    sig = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        bound = sig.bind(*args, **kwargs)
        with hold(bound.arguments["run_dir"], bound.arguments.get("dist")):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
