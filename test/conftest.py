"""Test environment: every test process gets its own DDS domain on localhost and headless MuJoCo.

The domain id is reserved with an exclusive file lock, so concurrent test runs
on one machine (two developers, CI beside a session) never see each other's
topics. Subprocesses started by tests inherit these variables.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

import pytest

_DOMAIN_LOCK = None


def _reserve_domain_id() -> int:
    global _DOMAIN_LOCK
    lock_dir = Path(tempfile.gettempdir()) / "tdsg_ros_domains"
    lock_dir.mkdir(exist_ok=True)
    # Domain ids 1..100 keep the DDS ports in the range valid for every RMW.
    start = os.getpid() % 100
    for k in range(100):
        domain = 1 + (start + k) % 100
        handle = open(lock_dir / f"{domain}.lock", "w")  # noqa: SIM115 - held for the process lifetime
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        _DOMAIN_LOCK = handle
        return domain
    raise RuntimeError(f"no free ROS_DOMAIN_ID in 1..100 (locks under {lock_dir})")


os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = str(_reserve_domain_id())
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a test module: toy networks gain nothing from threads, and on a
    shared 2-core machine extra threads only contend (10-70x slower under load)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
