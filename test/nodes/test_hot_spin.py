"""HotSpinner: the nodes' lean dispatch loop serves what the executor served, in the same order."""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from std_msgs.msg import UInt32
from std_srvs.srv import Trigger

from tdsg_ros.nodes.hot_spin import HotSpinner


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _spin_until(spinner: HotSpinner, cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        spinner.spin_once(0.01)


def test_messages_services_timers_and_late_subscriptions(context):
    node = rclpy.create_node("hot", context=context)
    other = rclpy.create_node("other", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(other)
    got: list[tuple[str, int]] = []
    node.create_subscription(UInt32, "first", lambda m: got.append(("first", m.data)), 300)
    node.create_subscription(UInt32, "second", lambda m: got.append(("second", m.data)), 10)
    infos = []
    node.create_subscription(UInt32, "info", lambda m, info: infos.append((m.data, info)), 10)
    node.create_service(Trigger, "trigger", lambda req, res: setattr(res, "success", True) or res)
    ticks = []
    node.create_timer(0.01, lambda: ticks.append(1))
    spinner = HotSpinner(executor, node)
    pubs = {name: other.create_publisher(UInt32, name, 300) for name in ("first", "second", "info")}
    _spin_until(spinner, lambda: all(p.get_subscription_count() == 1 for p in pubs.values()))

    # Both ready at once: taken in the order the node created its subscriptions, as the executor does.
    pubs["second"].publish(UInt32(data=2))
    pubs["first"].publish(UInt32(data=1))
    time.sleep(0.3)  # both delivered before the next wait
    _spin_until(spinner, lambda: len(got) == 2)
    assert got == [("first", 1), ("second", 2)]

    # Every message of a stream arrives, once (the history holds them all).
    for k in range(200):
        pubs["first"].publish(UInt32(data=k))
    _spin_until(spinner, lambda: len(got) == 202)
    assert [d for name, d in got[2:]] == list(range(200))

    # A callback that takes the message info gets it.
    pubs["info"].publish(UInt32(data=7))
    _spin_until(spinner, lambda: infos)
    assert infos[0][0] == 7 and infos[0][1]["source_timestamp"] > 0

    # Services and timers go through the executor.
    client = other.create_client(Trigger, "trigger")
    _spin_until(spinner, client.service_is_ready)
    future = client.call_async(Trigger.Request())
    _spin_until(spinner, future.done)
    assert future.result().success
    assert ticks

    # A subscription created after the spinner started is served on the lean path too.
    late = []
    node.create_subscription(UInt32, "late", lambda m: late.append(m.data), 10)
    pub = other.create_publisher(UInt32, "late", 10)
    _spin_until(spinner, lambda: pub.get_subscription_count() == 1)
    pub.publish(UInt32(data=5))
    _spin_until(spinner, lambda: late == [5])
    assert any(s.topic_name == "/late" for s in spinner.subs)

    rclpy.try_shutdown(context=context)
    with pytest.raises(ExternalShutdownException):
        spinner.spin_once(0.01)


def test_two_nodes_of_one_process_share_a_spinner(context):
    """The composed agent's case: both nodes' subscriptions are served, and a message one node
    publishes to the other inside a callback is taken on a following turn, with nothing else
    arriving. (Order between the nodes is not promised: the executor's own turn, every 20 ms, may
    take a message in its order. Within a node, creation order holds.)"""
    first = rclpy.create_node("first", context=context)
    second = rclpy.create_node("second", context=context)
    outside = rclpy.create_node("outside", context=context)
    executor = SingleThreadedExecutor(context=context)
    for n in (first, second, outside):
        executor.add_node(n)
    order: list[str] = []
    relay = first.create_publisher(UInt32, "relay", 10)

    def on_first(m: UInt32) -> None:
        order.append("first")
        relay.publish(UInt32(data=m.data + 1))

    first.create_subscription(UInt32, "step", on_first, 10)
    second.create_subscription(UInt32, "step", lambda m: order.append("second"), 10)
    relayed: list[int] = []
    second.create_subscription(UInt32, "relay", lambda m: relayed.append(m.data), 10)
    spinner = HotSpinner(executor, [first, second])
    assert [s.topic_name for s in spinner.subs] == ["/step", "/step", "/relay"]
    pub = outside.create_publisher(UInt32, "step", 10)
    _spin_until(spinner, lambda: pub.get_subscription_count() == 2 and relay.get_subscription_count() == 1)

    pub.publish(UInt32(data=41))
    time.sleep(0.2)  # delivered to both before the next wait
    _spin_until(spinner, lambda: relayed)
    assert sorted(order) == ["first", "second"] and relayed == [42]
