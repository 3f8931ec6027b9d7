"""Private upstream code this package depends on is pinned, checked, and fenced off when it changes.

Two places reach past public API (issue 26 item 4): `tdsg_ros/bag/mcap_crc.py` copies rosbags'
`McapWriter.close_chunk` (and `BagWriter`'s fast path mirrors rosbags' two `write` methods), and
`tdsg_ros/nodes/hot_spin.py` drives rclpy's C wait set the way `Executor._take_subscription` does.
requirements.txt pins the versions that were checked; these tests fail, naming the method, as soon
as an installed version differs from what was checked, and show that the code then falls back to
upstream's own (public, slower) path instead of running a stale copy.
"""

from __future__ import annotations

import importlib.metadata
import re
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from tdsg_ros import pinned
from tdsg_ros.bag import mcap_crc
from tdsg_ros.nodes import hot_spin

REPO = Path(__file__).resolve().parents[2]
RECHECK = (
    "an upstream method this package copies or mirrors changed: diff it against the copy in {where}, "
    "update the copy, rerun test/bag/test_bag_crc.py and test/nodes/test_hot_spin.py, then record the "
    "new hash and version there and in requirements.txt"
)


def _pins() -> dict[str, str]:
    pins = {}
    for line in (REPO / "requirements.txt").read_text().splitlines():
        m = re.match(r"\s*([A-Za-z0-9_.-]+)\s*==\s*([^\s#;]+)", line)
        if m:
            pins[m.group(1).lower()] = m.group(2)
    return pins


@pytest.mark.parametrize(
    "dist, tested", [("rosbags", mcap_crc.TESTED_ROSBAGS), ("ros-jazzy-rclpy", hot_spin.TESTED_RCLPY)]
)
def test_requirements_pin_the_checked_version_and_it_is_installed(dist: str, tested: str) -> None:
    assert _pins().get(dist) == tested, f"requirements.txt must pin {dist}=={tested} (the version checked)"
    assert importlib.metadata.version(dist) == tested, f"installed {dist} is not the pinned {tested}"


def test_rosbags_methods_match_the_copied_source() -> None:
    for name, digest in mcap_crc.UPSTREAM_SHA256.items():
        assert pinned.source_sha256(name) == digest, f"{name}: " + RECHECK.format(
            where="tdsg_ros/bag/mcap_crc.py"
        )
    assert mcap_crc.changed_upstream() == []


def test_rclpy_private_surfaces_match_the_tested_shape() -> None:
    for name, signature in hot_spin.PYBIND_SIGNATURES.items():
        assert hot_spin.pybind_signature(name) == signature, f"_rclpy.{name}: " + RECHECK.format(
            where="tdsg_ros/nodes/hot_spin.py"
        )
    for name, digest in hot_spin.MIRRORED_SHA256.items():
        assert pinned.source_sha256(name) == digest, f"{name}: " + RECHECK.format(
            where="tdsg_ros/nodes/hot_spin.py"
        )
    assert hot_spin.changed_surfaces() == []


def test_the_checks_notice_a_changed_method(monkeypatch) -> None:
    """A check that cannot fail proves nothing: replace each mirrored method and it is named."""
    from rclpy.executors import Executor
    from rosbags.rosbag2.storage_mcap import McapWriter

    def close_chunk(self) -> None:  # a different body, as a newer rosbags would have
        self.chunks.append(None)

    monkeypatch.setattr(McapWriter, "close_chunk", close_chunk)
    assert mcap_crc.changed_upstream() == ["rosbags.rosbag2.storage_mcap:McapWriter.close_chunk"]
    monkeypatch.setattr(Executor, "_take_subscription", lambda self, sub: None)
    assert hot_spin.changed_surfaces() == ["rclpy.executors:Executor._take_subscription"]
    monkeypatch.setitem(hot_spin.PYBIND_SIGNATURES, "WaitSet.wait", "wait(self, timeout: float) -> None")
    assert "_rclpy.WaitSet.wait" in hot_spin.changed_surfaces()


@pytest.fixture
def fresh_checks():
    """The once-per-process verdicts recomputed for one test, and again after it."""
    mcap_crc.upstream_unchanged.cache_clear()
    hot_spin.lean_path_ok.cache_clear()
    yield
    mcap_crc.upstream_unchanged.cache_clear()
    hot_spin.lean_path_ok.cache_clear()


def test_another_rosbags_writes_with_its_own_code(fresh_checks, monkeypatch, tmp_path: Path) -> None:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from tdsg_ros.bag import messages as M
    from tdsg_ros.bag.read import McapScanner, resolve
    from tdsg_ros.bag.write import BagWriter

    name = "rosbags.rosbag2.storage_mcap:McapWriter.close_chunk"
    monkeypatch.setitem(mcap_crc.UPSTREAM_SHA256, name, "0" * 64)  # as if another rosbags were installed
    with pytest.warns(RuntimeWarning, match=re.escape(name)):
        w = BagWriter(tmp_path / "bag", ["/tdsg/observation"])
    with w:
        assert not w.crc and not w._fast  # neither the copied close_chunk nor the mirrored write
        for k in range(20):
            w.write("/tdsg/observation", M.observation(np.full(4, float(k))), k * 1000)
    with open(tmp_path / "bag" / "bag.mcap", "rb") as f:
        found = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert found and all(c.uncompressed_crc == 0 for c in found)  # rosbags' own chunks
    scanner = McapScanner(resolve(tmp_path / "bag").files)
    for _ in scanner.batches():
        pass
    assert sum(scanner.message_counts.values()) == 20 and not scanner.state.corrupt


def test_another_rclpy_spins_through_the_executor(fresh_checks, monkeypatch) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import UInt32

    monkeypatch.setitem(hot_spin.PYBIND_SIGNATURES, "WaitSet.wait", "wait(self, timeout: float) -> None")
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("pinned", context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        got: list[int] = []
        node.create_subscription(UInt32, "pinned_topic", lambda m: got.append(m.data), 10)
        pub = node.create_publisher(UInt32, "pinned_topic", 10)
        with pytest.warns(RuntimeWarning, match=r"_rclpy\.WaitSet\.wait"):
            spinner = hot_spin.HotSpinner(executor, node)
        assert not spinner.lean and not hasattr(spinner, "_wait_set")
        end = time.monotonic() + 10
        while len(got) < 3:
            assert time.monotonic() < end, "the executor fallback delivered nothing"
            pub.publish(UInt32(data=len(got)))
            spinner.spin_once(0.05)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # once per process, not per spinner
            assert not hot_spin.HotSpinner(executor, node).lean
    finally:
        rclpy.try_shutdown(context=ctx)
