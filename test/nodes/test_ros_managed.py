"""Managed (lifecycle) planner and controller over real DDS, driven through the lifecycle services that
`ros2 lifecycle set` calls (`<node>/change_state` with a transition, `<node>/get_state`).

Unconfigured: no topics. Configured (inactive): the run is loaded and the publishers exist, but no
observation is answered. Active: every observation gets the policy's subgoal and command.
Deactivated: nothing answered again; activated again: answered again. A bad run fails configure
without ending the process; cleanup and shutdown take the endpoints away; SIGINT exits 0.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from ros_harness import Graph, Probe, start_node, stop_node, train_tiny_run, wait_for  # noqa: E402
from std_msgs.msg import Float32MultiArray, Float64MultiArray  # noqa: E402

from tdsg_ros.nodes import qos  # noqa: E402

pytestmark = pytest.mark.ros

ENV = "pointmaze-medium"
NODES = ("/planner", "/controller")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("runs") / "tiny", ENV)


class Lifecycle:
    """What `ros2 lifecycle get|set NODE ...` does: the node's lifecycle services."""

    def __init__(self, probe: Probe) -> None:
        self.probe = probe
        self.change = {n: probe.create_client(ChangeState, f"{n}/change_state") for n in NODES}
        self.get = {n: probe.create_client(GetState, f"{n}/get_state") for n in NODES}
        for client in [*self.change.values(), *self.get.values()]:
            assert client.wait_for_service(timeout_sec=60), client.srv_name

    # wait_for_service sees the request path matched; the reply path can still be matching, and a
    # reply sent then is lost (seen once in a full suite at load 5). So a request that is not
    # answered in TRY_S is sent again: get_state is idempotent, and a change_state whose reply was
    # lost is recognised by the state it reached.
    TRY_S, TRIES = 20.0, 3
    GOAL = {Transition.TRANSITION_CONFIGURE: State.PRIMARY_STATE_INACTIVE,
            Transition.TRANSITION_ACTIVATE: State.PRIMARY_STATE_ACTIVE,
            Transition.TRANSITION_DEACTIVATE: State.PRIMARY_STATE_INACTIVE,
            Transition.TRANSITION_CLEANUP: State.PRIMARY_STATE_UNCONFIGURED,
            Transition.TRANSITION_INACTIVE_SHUTDOWN: State.PRIMARY_STATE_FINALIZED}  # fmt: skip

    def _try(self, client, request):
        future = client.call_async(request)
        deadline = time.monotonic() + self.TRY_S
        while time.monotonic() < deadline and not future.done():
            time.sleep(0.01)
        if future.done():
            return future.result()
        client.remove_pending_request(future)
        return None

    def state(self, node: str) -> int:
        for _ in range(self.TRIES):
            reply = self._try(self.get[node], GetState.Request())
            if reply is not None:
                return reply.current_state.id
        raise AssertionError(f"{node}/get_state: no answer to {self.TRIES} requests")

    def set(self, node: str, transition: int) -> bool:
        request = ChangeState.Request(transition=Transition(id=transition))
        for _ in range(self.TRIES):
            reply = self._try(self.change[node], request)
            if reply is not None:
                return reply.success
            if self.state(node) == self.GOAL.get(transition):  # it ran; only the reply was lost
                return True
        raise AssertionError(f"{node}/change_state: no answer to {self.TRIES} requests")


def _loop_once(probe: Probe, pubs, obs: np.ndarray, goal: np.ndarray, boxes, expect: bool) -> None:
    """Publish a goal and one observation; wait for one subgoal and one command, or see none come."""
    from tdsg_ros.nodes.conversions import to_float64_array

    before = [len(b) for b in boxes]
    pubs[1].publish(to_float64_array(goal, "goal"))
    time.sleep(0.3)
    pubs[0].publish(to_float64_array(obs, "observation"))
    if expect:
        answered = lambda: all(len(b) > n for b, n in zip(boxes, before, strict=True))  # noqa: E731
        wait_for(answered, 20, "a subgoal and a command")
    else:
        time.sleep(1.5)
        assert [len(b) for b in boxes] == before, "an inactive node answered"


def _writers(probe: Probe) -> tuple[int, int]:
    return probe.count_publishers("/tdsg/subgoal"), probe.count_publishers("/tdsg/command")


def test_lifecycle_transitions_gate_the_loop(tiny_run):
    from tdsg_learning import agents, envs

    env = envs.make(ENV)
    obs = env.reset(seed=1)
    goal = env.goal_observation()
    policy = agents.load_policy(tiny_run)
    proc = start_node("managed_agent", {"run": str(tiny_run)})
    graph = Graph()
    try:
        probe = graph.add(Probe())
        life = Lifecycle(probe)
        assert [life.state(n) for n in NODES] == [State.PRIMARY_STATE_UNCONFIGURED] * 2
        assert _writers(probe) == (0, 0)

        subs = probe.listen("/tdsg/subgoal", Float32MultiArray, qos.SUBGOAL)
        commands = probe.listen("/tdsg/command", Float64MultiArray, qos.COMMAND)
        pubs = (
            probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION),
            probe.create_publisher(Float64MultiArray, "/tdsg/goal", qos.GOAL),
        )
        for n in NODES:
            assert life.set(n, Transition.TRANSITION_CONFIGURE), n
            assert life.state(n) == State.PRIMARY_STATE_INACTIVE
        wait_for(lambda: _writers(probe) == (1, 1), 20, "the publishers created at configure")
        assert probe.count_subscribers("/tdsg/observation") == 0  # inactive: not listening
        _loop_once(probe, pubs, obs, goal, (subs, commands), expect=False)

        for n in NODES:
            assert life.set(n, Transition.TRANSITION_ACTIVATE), n
            assert life.state(n) == State.PRIMARY_STATE_ACTIVE
        wait_for(lambda: pubs[0].get_subscription_count() >= 2 and pubs[1].get_subscription_count() >= 1,
                 20, "the subscriptions created at activate")  # fmt: skip
        _loop_once(probe, pubs, obs, goal, (subs, commands), expect=True)
        cond = policy.subgoal(obs, goal)
        np.testing.assert_allclose(np.asarray(subs[-1].data), cond, atol=1e-5)
        np.testing.assert_allclose(np.asarray(commands[-1].data), policy.act(obs, cond), atol=1e-5)

        for n in NODES:
            assert life.set(n, Transition.TRANSITION_DEACTIVATE), n
            assert life.state(n) == State.PRIMARY_STATE_INACTIVE
        wait_for(lambda: pubs[0].get_subscription_count() == 0, 20, "the subscriptions to go")
        _loop_once(probe, pubs, obs, goal, (subs, commands), expect=False)

        for n in NODES:  # active again: the controller's pairing starts afresh, the loop answers
            assert life.set(n, Transition.TRANSITION_ACTIVATE), n
        wait_for(lambda: pubs[0].get_subscription_count() >= 2, 20, "the subscriptions again")
        _loop_once(probe, pubs, obs, goal, (subs, commands), expect=True)
        np.testing.assert_allclose(np.asarray(commands[-1].data), policy.act(obs, cond), atol=1e-5)

        for n in NODES:
            assert life.set(n, Transition.TRANSITION_DEACTIVATE), n
            assert life.set(n, Transition.TRANSITION_CLEANUP), n
            assert life.state(n) == State.PRIMARY_STATE_UNCONFIGURED
        wait_for(lambda: _writers(probe) == (0, 0), 20, "the publishers to go at cleanup")
        for n in NODES:  # configure again after a cleanup (the deploy.* parameters stay declared)
            assert life.set(n, Transition.TRANSITION_CONFIGURE), n
            assert life.set(n, Transition.TRANSITION_INACTIVE_SHUTDOWN), n
            assert life.state(n) == State.PRIMARY_STATE_FINALIZED
        assert proc.poll() is None, "a finalized node keeps its process (SIGINT ends it)"
    finally:
        graph.close()
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_a_bad_run_fails_configure_and_the_process_lives_on(tmp_path):
    proc = start_node("managed_agent", {"run": str(tmp_path / "missing")})
    graph = Graph()
    try:
        probe = graph.add(Probe())
        life = Lifecycle(probe)
        assert not life.set("/planner", Transition.TRANSITION_CONFIGURE)
        assert life.state("/planner") == State.PRIMARY_STATE_UNCONFIGURED
        assert proc.poll() is None
    finally:
        graph.close()
        rc, out = stop_node(proc)
    assert rc == 0, out
    missing = tmp_path / "missing"
    assert f"configure failed: planner: parameter 'run' = '{missing}': no such run directory" in out, out


def test_ros_up_and_eval_managed(tiny_run, tmp_path):
    """`tdsg ros up --managed` plays the lifecycle manager: both nodes configured and active, the
    lockstep loop runs and records; `tdsg ros eval --managed` gives the unmanaged graph's episodes."""
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from cli_harness import run_cli
    from std_msgs.msg import Bool

    from tdsg_ros.bag.convert import convert

    bag = tmp_path / "bag"
    tdsg = Path(sys.executable).parent / "tdsg"
    proc = subprocess.Popen(
        [str(tdsg), "ros", "up", "--run", str(tiny_run), "--record", str(bag), "--managed"],
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    graph = Graph()
    try:
        probe = graph.add(Probe())
        success = probe.listen("/tdsg/success", Bool, qos.SUCCESS)
        wait_for(lambda: len(success) >= 20 or proc.poll() is not None, 120, "20 lockstep steps")
        assert proc.poll() is None, proc.communicate()[0]
        life = Lifecycle(probe)
        assert [life.state(n) for n in NODES] == [State.PRIMARY_STATE_ACTIVE] * 2
    finally:
        graph.close()
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
    assert proc.returncode == 0, out
    assert "stopped managed_agent, sim_bridge, recorder" in out, out
    assert convert(bag, tmp_path / "up.npz").rows >= 20

    rows = {}
    for flag in ("--managed", ""):
        path = tmp_path / f"eval{flag}.json"
        res = run_cli("ros", "eval", "--run", str(tiny_run), "--episodes", "1", "--max-steps", "30",
                      "--record", "", "--out", str(path), *([flag] if flag else []), timeout=300)  # fmt: skip
        assert res.returncode == 0, res.stderr + res.stdout
        rows[flag] = json.loads(path.read_text())["episodes"]
    assert rows["--managed"] == rows[""] and len(rows[""]) == 5
