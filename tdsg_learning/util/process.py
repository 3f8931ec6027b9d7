"""Child processes that do not outlive their parent, and import nothing from the caller's directory."""

from __future__ import annotations

import os
import signal
import sys

PARENT_ENV = "TDSG_PARENT_PID"  # set by the parent: the pid the child must not outlive


def child_env(env: dict[str, str]) -> dict[str, str]:
    """`env` plus the marker `exit_with_parent` checks in the child."""
    return {**env, PARENT_ENV: str(os.getpid())}


def exit_with_parent(sig: int = signal.SIGTERM) -> None:
    """Linux: have the kernel send `sig` to this process when its parent dies.

    A bench job's trainer must not outlive the worker that started it: a Ray worker killed mid-job
    is retried, and an orphaned trainer would keep writing the run directory the retry resumes.
    Only acts when the parent asked for it (`child_env`); elsewhere a no-op."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1  # from <linux/prctl.h>
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(sig), 0, 0, 0)
    if os.getppid() != int(parent):  # the parent died before the request was in place
        os.kill(os.getpid(), sig)


def python_module(module: str) -> list[str]:
    """`python -P -m MODULE` with this interpreter: `-m` alone puts the caller's working directory first
    on sys.path, so a `yaml.py` (or `numpy.py`) there would be imported by the child and run."""
    return [sys.executable, "-P", "-m", module]
