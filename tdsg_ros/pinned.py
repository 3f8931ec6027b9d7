"""Upstream code this package copies or relies on beyond public API, pinned by its source.

`tdsg_ros.bag.mcap_crc` copies a rosbags method and `tdsg_ros.nodes.hot_spin` repeats what an
rclpy executor method does. Each records the SHA-256 of the installed source of those methods for
the version requirements.txt pins; `changed` names those that differ in the installed version, and
`warn_changed` says once what the caller falls back to. No rclpy or rosbags import here: the
modules named are imported only when checked.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import inspect
import warnings
from collections.abc import Mapping
from typing import Any


def source_sha256(ref: str) -> str | None:
    """SHA-256 of the installed source of `module:qualname`; None when it cannot be found or read."""
    module_name, qualname = ref.split(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            obj = getattr(obj, part)
        source = inspect.getsource(obj)
    except (ImportError, AttributeError, OSError, TypeError):
        return None
    return hashlib.sha256(source.encode()).hexdigest()


def changed(expected: Mapping[str, str]) -> list[str]:
    """The `module:qualname` refs whose installed source hash is not the recorded one."""
    return [ref for ref, digest in expected.items() if source_sha256(ref) != digest]


def warn_changed(dist: str, tested: str, what: list[str], fallback: str, where: str) -> None:
    """One RuntimeWarning: installed `dist` differs from `tested` in `what`; the caller uses `fallback`."""
    try:
        version = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        version = "(not installed as a distribution)"
    warnings.warn(
        f"{dist} {version} differs from the tested {tested} in {', '.join(what)}: {fallback}; see {where}",
        RuntimeWarning,
        stacklevel=3,
    )
