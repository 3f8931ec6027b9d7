"""`tdsg ros up`'s nodes do not outlive it and do not import from the caller's directory."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ros_harness import Graph, Probe, train_tiny_run, wait_for

from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    return train_tiny_run(tmp_path_factory.mktemp("runs") / "tiny")


def _children(pid: int) -> list[int]:
    """The pids whose parent is `pid` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigkilled_ros_up_leaves_no_node_and_a_readable_bag(tiny_run, tmp_path):
    """SIGKILL cannot be handled: the nodes must learn of it from the kernel (PR_SET_PDEATHSIG).
    Started from a directory holding a `yaml.py`, which no node may import (-P / PYTHONSAFEPATH)."""
    from std_msgs.msg import Bool

    from tdsg_ros import topics as T
    from tdsg_ros.bag.convert import convert
    from tdsg_ros.bag.read import resolve

    cwd = tmp_path / "work"
    cwd.mkdir()
    marker = tmp_path / "imported"
    (cwd / "yaml.py").write_text(f"open({str(marker)!r}, 'a').write('x')\nraise ImportError('not yaml')\n")
    bag = tmp_path / "bag"
    tdsg = Path(sys.executable).parent / "tdsg"  # the console script: its own dir on sys.path, not cwd
    proc = subprocess.Popen(
        [str(tdsg), "ros", "up", "--run", str(tiny_run), "--record", str(bag)],
        cwd=cwd, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    graph = Graph()
    try:
        probe = graph.add(Probe())
        success = probe.listen(T.SUCCESS.name, Bool, qos.SUCCESS)
        wait_for(lambda: len(success) >= 20 or proc.poll() is not None, 90, "20 lockstep steps")
        assert proc.poll() is None, proc.communicate()[0]
        nodes = _children(proc.pid)
        assert len(nodes) == 3, nodes  # recorder, sim_bridge, agent
        # The agent's temporary params file is gone once the graph is up: a SIGKILL cannot leak it.
        argv = [Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0") for p in nodes]
        temp = [Path(a.decode()) for args in argv for a in args if b"tdsg-agent-" in a]
        assert len(temp) == 1 and not temp[0].exists(), temp
        proc.kill()
        out, _ = proc.communicate(timeout=10)
        deadline = time.monotonic() + 30
        while any(_alive(p) for p in nodes) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [p for p in nodes if _alive(p)]
    finally:
        graph.close()
        for p in _children(proc.pid) + [p for p in locals().get("nodes", []) if _alive(p)]:
            os.kill(p, signal.SIGKILL)  # nothing of this test outlives it
    assert not left, f"nodes {left} outlived a SIGKILLed tdsg ros up:\n{out}"
    assert not marker.exists(), "a node imported yaml.py from the working directory"
    assert (bag / "metadata.yaml").is_file(), out  # the recorder finalised the bag on its SIGTERM
    assert T.OBSERVATION.name in {t["topic_metadata"]["name"] for t in
                                  resolve(bag).metadata["topics_with_message_count"]}  # fmt: skip
    assert convert(bag, tmp_path / "up.npz").rows >= 20


def test_a_second_loop_on_the_domain_is_refused_before_recording(tiny_run, tmp_path):
    """Two `tdsg ros up` on one domain and namespace recorded each other's robot (1,491
    observations against 769 commands in one bag). The second one, and a `tdsg ros eval`, now
    refuse at once with exit 2 and no bag, and the running one goes on; a publisher that stays on
    the observation topic of a running graph stops it (exit 1), its bag finalised."""
    from cli_harness import error_line, run_cli
    from std_msgs.msg import Bool, Float64MultiArray

    from tdsg_ros import topics as T
    from tdsg_ros.bag.convert import convert

    bag, second = tmp_path / "bag", tmp_path / "second"
    tdsg = Path(sys.executable).parent / "tdsg"
    proc = subprocess.Popen(
        [str(tdsg), "ros", "up", "--run", str(tiny_run), "--record", str(bag)],
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    graph = Graph()
    try:
        probe = graph.add(Probe())
        success = probe.listen(T.SUCCESS.name, Bool, qos.SUCCESS)
        wait_for(lambda: len(success) >= 20 or proc.poll() is not None, 90, "20 lockstep steps")
        assert proc.poll() is None, proc.communicate()[0]
        # What it names first depends on how far discovery got; some of the running graph it names.
        busy = (
            r"namespace / on ROS_DOMAIN_ID \d+ already has tdsg topics or nodes: "
            r"/\S+ .*/(sim_bridge|planner|recorder)\b"
        )
        t0 = time.monotonic()
        res = run_cli("ros", "up", "--run", str(tiny_run), "--record", str(second), timeout=120)
        error_line(res, 2, r"^tdsg ros up: error: " + busy)
        assert not second.exists()
        res = run_cli("ros", "eval", "--run", str(tiny_run), "--episodes", "1", "--record", str(second))
        error_line(res, 2, r"^tdsg ros eval: error: " + busy)
        assert not second.exists()
        assert time.monotonic() - t0 < 120
        assert proc.poll() is None, "the first graph must not be disturbed by a refused second one"
        # A writer that appears mid-run (one the check before the start could not see yet).
        probe.create_publisher(Float64MultiArray, T.OBSERVATION.name, qos.OBSERVATION)
        out, _ = proc.communicate(timeout=60)
    finally:
        graph.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, out
    assert "warning: another loop appeared in this namespace: /tdsg/observation (published by " in out, out
    assert "another loop stayed in this namespace for 15 s: /tdsg/observation (published by " in out, out
    assert (bag / "metadata.yaml").is_file(), out
    assert convert(bag, tmp_path / "up.npz").rows >= 20


def test_second_writers_are_named_by_the_checks_after_wiring():
    """`preflight.check_wired` / `second_writer` (the checks a graph that missed another loop in its
    first window runs once its nodes are up, and `Watch` mid-run): one writer per loop topic is ours,
    two are another loop."""
    from std_msgs.msg import Float64MultiArray

    from tdsg_ros import topics as T
    from tdsg_ros.system import preflight

    graph = Graph()
    try:
        probe = graph.add(Probe("tdsg_bringup"))
        ours = graph.add(Probe("sim_bridge"))
        ours.create_publisher(Float64MultiArray, T.OBSERVATION.name, qos.OBSERVATION)
        wait_for(lambda: probe.count_publishers(T.OBSERVATION.name) == 1, 20, "our writer")
        preflight.check_wired(probe)
        assert preflight.second_writer(probe) == ""
        theirs = graph.add(Probe("other_bridge"))
        theirs.create_publisher(Float64MultiArray, T.OBSERVATION.name, qos.OBSERVATION)
        wait_for(lambda: probe.count_publishers(T.OBSERVATION.name) == 2, 20, "their writer")
        wait_for(lambda: "/other_bridge" in preflight.second_writer(probe), 20, "its node name")
        with pytest.raises(preflight.GraphBusy, match=r"another loop writes our topics: /tdsg/observation "
                           r"\(published by /other_bridge, /sim_bridge\)"):  # fmt: skip
            preflight.check_wired(probe)
    finally:
        graph.close()
