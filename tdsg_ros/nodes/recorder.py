"""Recorder node: topics on the ROS graph -> a rosbag2 bag (MCAP, zstd chunks, offered QoS in metadata).

Long module: one node that stands in for `ros2 bag record` (graph discovery, QoS matching, raw
CDR recording, /clock stamping, periodic chunk flushes, parameters); its helpers are small
functions at the top and the rest is the Node's state, which would scatter if split.

What it does, in the manner of `ros2 bag record` (which is not obtainable here):

- `topics` names the topics to record (default: everything the sim bridge publishes plus
  /tdsg/subgoal and /tdsg/command, i.e. what `tdsg bag convert` needs and the episode
  context); `all_topics:=true` records every topic that appears instead (except /rosout and
  /parameter_events).
- Each topic's type is discovered from the graph (`get_topic_names_and_types`), so a topic is
  subscribed once a publisher for it exists; discovery is polled every `discovery_period`
  seconds of wall time, also with `use_sim_time` (a stopped /clock must not stop discovery).
- The subscription QoS adapts to the publishers, as rosbag2's does: reliable if every
  publisher offers reliable (else best effort), transient local if every publisher offers
  transient local (else volatile). So latched topics (/tdsg/episode, /tdsg/markers) are
  recorded with the messages published before the recorder started.
- Subscriptions are `raw=True`: the CDR bytes go into the bag unchanged (`BagWriter.write_raw`);
  metadata.yaml and the MCAP channels carry the publisher's offered QoS as the graph reports it.
- Log time (bag stamp) = when the message was sent. By default (`stamp_source:=source`) the
  DDS source timestamp of the sample: the publisher's system clock when it published, from the
  rmw message info. On one host (or hosts with synchronised clocks) that is causal order: in a
  lockstep loop the command is stamped after the observation it answers and the next
  observation after that command, whatever order the samples reach the recorder in. Reception
  order is not causal: a publisher hands a sample to each reader in turn, and a fast
  subscriber's answer can reach the recorder before the question it answers did
  (`benchmarks/bag_order.py`: 2.5-4.4% of a lockstep loop's observation/command pairs by
  reception time, none by source time). Messages wait in a buffer and are written in stamp
  order once `reorder_window` seconds of newer data (or wall time) have passed, so the bag's
  file order is stamp order.
  `stamp_source:=reception` stamps with the DDS reception timestamp (one clock, the
  recorder's: for publishers on other hosts whose clocks are not synchronised), and
  `stamp_source:=callback` with the time the callback runs (rclpy's EventsExecutor in these
  wheels raises on message-info callbacks, so in-process users of that executor need it).
  With `use_sim_time:=true` the stamp is the sim time of the last /clock sample sent (or
  received, by the same rule) before the message, from the recorder's own /clock reader (0
  before the first /clock). A recorded /clock message is stamped with its own time.
- SIGINT/SIGTERM finalise the bag (summary, footer, metadata.yaml) and exit 0. Every
  `flush_period` seconds the pending chunk is closed and flushed, so a SIGKILL loses at most
  that much plus the reorder buffer: the bag (no metadata.yaml, no MCAP summary) is read by
  `tdsg bag info` / `tdsg bag convert` up to its last complete chunk. `BagWriter` alone flushes only every
  1 MiB chunk, which at a low message rate can be minutes of data.
- A message that cannot be stored (too short to be CDR, write error, a topic whose type is
  not a ROS 2 Jazzy type) is counted and logged (throttled); the node keeps recording.

In-process use (the bringup, `tdsg ros eval`): `Recorder(output=..., topics=[...])` is an
ordinary node to add to an executor; `rotate(new_output)` closes the bag and continues into
a new one (one bag per episode), `close()` finalises, `counts` / `subscribed` tell what was
recorded. All three may be called from another thread than the executor's.
"""

from __future__ import annotations

import bisect
import heapq
import importlib
import itertools
import struct
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.expand_topic_name import expand_topic_name
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from tdsg_ros import topics as T
from tdsg_ros.bag.write import BagWriter
from tdsg_ros.nodes.common import StartupError, declare, run_node

WARN_PERIOD_S = 2.0  # throttle of repeated warnings
# What the sim bridge publishes plus the loop's subgoal and command (the topic table's `record`
# column), relative so a namespaced recorder records its namespace's loop (/clock stays global).
DEFAULT_TOPICS = [t.node_name for t in T.recorded_by_default()]
# Never recorded by all_topics: the log stream (our own warnings would feed it) and parameter noise.
SKIPPED_IN_ALL = {"/rosout", "/parameter_events"}
STAMP_SOURCES = ("source", "reception", "callback")
_CDR_HEADER = 4  # every CDR message starts with a 4-byte encapsulation header
_TIME = struct.Struct("<iI")  # builtin_interfaces/Time (sec, nanosec) after the CDR header
_CLOCK_HISTORY = 4096  # /clock samples kept for stamping (trimmed by half when full)
# Longest a message waits for older ones still on their way: DDS delivery on one host is well
# under this; it bounds the buffer (and what a SIGKILL loses beyond the last flushed chunk).
REORDER_WINDOW_S = 0.5
# How the recorder's own /clock reader subscribes: like rclpy's TimeSource, best effort, so it
# matches any /clock publisher.
_CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                        reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


def clock_ns(cdr: bytes | memoryview) -> int:
    """The time in a serialized rosgraph_msgs/Clock message, in nanoseconds."""
    sec, nsec = _TIME.unpack_from(cdr, _CDR_HEADER)
    return sec * 1_000_000_000 + nsec


def message_class(msgtype: str) -> Any:
    """The rclpy message class of a type name such as `std_msgs/msg/Float64MultiArray`."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"{msgtype!r} is not a message type name (package/msg/Name)")
    module = importlib.import_module(f"{parts[0]}.msg")
    return getattr(module, parts[2])


def subscription_qos(offered: Sequence[QoSProfile], depth: int) -> QoSProfile:
    """A profile compatible with every offered one that loses as little as they allow.

    Reliable only if all publishers are reliable (a reliable reader does not match a
    best-effort writer); transient local only if all are (same rule for durability), so a
    latched publisher's history is delivered on matching.
    """
    reliable = bool(offered) and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def matches(requested: QoSProfile, offered: QoSProfile) -> bool:
    """Does a publisher offering `offered` match a subscription requesting `requested`?"""
    reliable, latched = ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL
    if requested.reliability == reliable and offered.reliability != reliable:
        return False
    return not (requested.durability == latched and offered.durability != latched)


def close_pending_chunk(writer: BagWriter) -> bool:
    """Close and flush the bag's pending MCAP chunk if it holds messages; False if nothing to do.

    Reaches into rosbags' `McapWriter` (the same members `BagWriter`'s fast path relies on and
    checks); with another layout it does nothing, and the bag is then flushed per 1 MiB chunk.
    """
    rb = getattr(writer, "_writer", None)
    st = getattr(rb, "storage", None)
    chunk = getattr(st, "chunk", None)
    if not (hasattr(st, "close_chunk") and hasattr(st, "bio") and hasattr(chunk, "msgs")):
        return False
    # Schema/channel records alone stay pending: a chunk needs messages for a valid time range.
    if not any(chunk.msgs.values()):
        return False
    st.close_chunk()
    st.bio.flush()
    return True


class Recorder(Node):
    """Records the configured topics into a rosbag2 bag directory (`output`)."""

    def __init__(
        self, output: str | None = None, topics: Sequence[str] | None = None, name: str = "recorder", **kwargs
    ) -> None:
        overrides = list(kwargs.pop("parameter_overrides", []))
        if output is not None:
            overrides.append(Parameter("output", Parameter.Type.STRING, str(output)))
        if topics is not None:
            overrides.append(Parameter("topics", Parameter.Type.STRING_ARRAY, [str(t) for t in topics]))
        super().__init__(name, parameter_overrides=overrides, **kwargs)
        try:
            self._setup()
        except BaseException:
            # An in-process caller gets the error without a half-built node left on the graph.
            if getattr(self, "_writer", None) is not None:
                self._writer.close()
            self.destroy_node()
            raise

    def _setup(self) -> None:
        out, period, flush, window = self._read_parameters()
        # Callback stamps are taken in write order already.
        self._window_ns = 0 if self.stamp_source == "callback" else int(window * 1e9)
        self._held: list[tuple[int, int, str, bytes, int]] = []  # heap of (key, seq, topic, cdr, stamp)
        self._seq = itertools.count()
        self._newest = 0  # the newest ordering key seen

        self._lock = threading.Lock()  # guards the writer against rotate()/close() from other threads
        self._writer: BagWriter | None = None
        self.output = self._open(out, "output")
        self.subscribed: dict[str, str] = {}  # topic -> type, once subscribed
        self._subs: dict[str, Any] = {}
        self._offered: dict[str, list[QoSProfile]] = {}  # the profiles the subscription was chosen for
        self._skipped: dict[str, str] = {}  # topic -> why it is not recorded (warned once)
        self.dropped = 0  # messages not stored (bad CDR, write failure, bag closed)
        # Sim-time stamping: (ordering key, sim time) of every /clock sample, in arrival order.
        # Created before any recorded topic's reader, so when both are ready the executor takes
        # /clock first.
        self._clock_key: list[int] = []
        self._clock_sim: list[int] = []
        self.clock_topic = expand_topic_name(T.CLOCK.node_name, self.get_name(), self.get_namespace())
        if self.use_sim_time:
            self.create_subscription(message_class("rosgraph_msgs/msg/Clock"), self.clock_topic,
                                     self._callback(self._on_clock), _CLOCK_QOS, raw=True)
        self._wall = Clock(clock_type=ClockType.STEADY_TIME)  # timers that run without /clock
        self._discover()
        self.create_timer(period, self._discover, clock=self._wall)
        if flush > 0:
            self.create_timer(flush, self._flush, clock=self._wall)
        if self._window_ns:
            self.create_timer(max(window / 2, 0.01), self._release_due, clock=self._wall)
        what = "all topics" if self.all_topics else ", ".join(sorted(self.wanted))
        stamps = "sim time (/clock)" if self.use_sim_time else "system time"
        self.get_logger().info(
            f"recorder: writing {self.output} ({what}; stamps: {self.stamp_source} time, {stamps})")

    def _read_parameters(self) -> tuple[str, float, float, float]:
        """Declare and check the parameters; (output, discovery_period, flush_period, reorder_window)."""
        out = declare(self, "output", "", "bag directory to write (must not exist)", read_only=True)
        try:
            self.declare_parameter(
                "topics", DEFAULT_TOPICS,
                ParameterDescriptor(description="topics to record (names are expanded like any topic name)",
                                    type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True))
        except Exception as exc:  # e.g. -p topics:=/a (a string, not a string array)
            raise StartupError(f"recorder: parameter 'topics': expected a string array like "
                               f"\"['/a', '/b']\": {exc}") from exc
        wanted = [str(t) for t in self.get_parameter("topics").value]
        self.all_topics = bool(declare(
            self, "all_topics", False,
            "record every topic that appears (except /rosout, /parameter_events) instead of `topics`",
            read_only=True))
        self.depth = int(declare(self, "depth", 100, "subscription queue depth per topic", read_only=True))
        period = float(declare(self, "discovery_period", 0.1, "seconds (wall time) between graph polls",
                               read_only=True))
        flush = float(declare(self, "flush_period", 1.0, "seconds (wall time) between chunk flushes: what "
                              "a SIGKILL can lose at most (0: only every 1 MiB chunk)", read_only=True))
        if not out:
            raise StartupError("recorder: parameter 'output' is required (a new bag directory)")
        if self.depth < 1:
            raise StartupError(f"recorder: parameter 'depth' = {self.depth}: must be >= 1")
        if period <= 0:
            raise StartupError(f"recorder: parameter 'discovery_period' = {period}: must be > 0")
        if not self.all_topics and not wanted:
            raise StartupError("recorder: parameter 'topics' is empty (or set all_topics:=true)")
        try:
            self.wanted = {expand_topic_name(t, self.get_name(), self.get_namespace()) for t in wanted}
        except Exception as exc:  # rclpy raises its own error types for invalid names
            raise StartupError(f"recorder: parameter 'topics': invalid topic name: {exc}") from exc
        self.use_sim_time = bool(self.get_parameter("use_sim_time").value)
        self.stamp_source = declare(
            self, "stamp_source", "source",
            "source: the DDS source time of each sample (when it was published; causal order on "
            "one host); reception: the DDS reception time (the recorder's clock); both need "
            "message-info callbacks, which rclpy's EventsExecutor does not deliver in these wheels; "
            "callback: the time the callback runs (any executor)", read_only=True)
        if self.stamp_source not in STAMP_SOURCES:
            raise StartupError(f"recorder: parameter 'stamp_source' = {self.stamp_source!r}: "
                               f"expected one of {STAMP_SOURCES}")
        window = float(declare(
            self, "reorder_window", REORDER_WINDOW_S,
            "seconds a message waits so that later-arriving older ones are written before it",
            read_only=True))
        if not 0 <= window < 60:
            raise StartupError(f"recorder: parameter 'reorder_window' = {window}: must be in [0, 60) s")
        return out, period, flush, window

    # -- bag -------------------------------------------------------------------------------------
    def _open(self, out: str, param: str) -> Path:
        path = Path(out).expanduser()
        if path.exists():
            raise StartupError(f"recorder: parameter '{param}' = {out!r}: exists already; choose a new path")
        if not path.parent.is_dir():
            raise StartupError(f"recorder: parameter '{param}' = {out!r}: parent directory does not exist")
        try:
            self._writer = BagWriter(path, custom_data=self._writer_custom_data())
        except (OSError, ValueError) as exc:
            raise StartupError(f"recorder: parameter '{param}' = {out!r}: cannot create the bag: {exc}") \
                from exc
        return path

    def _add_to_bag(self, writer: BagWriter, topic: str) -> None:
        writer.add_topic(T.TopicSpec.from_qos(topic, self.subscribed[topic], self._offered[topic][0]))

    def rotate(self, output: str | Path) -> Path:
        """Finalise the current bag and record on into a new one at `output` (must not exist)."""
        path = Path(output).expanduser()
        if path.exists():
            raise FileExistsError(f"recorder: bag output {path} exists already")
        with self._lock:
            if self._writer is not None:
                self._release(None)
                self._writer.close()
            self._writer = BagWriter(path, custom_data=self._writer_custom_data())
            for topic in self.subscribed:
                self._add_to_bag(self._writer, topic)
            old, self.output = self.output, path
        self.get_logger().info(f"recorder: {old} finalised; now writing {path}")
        return old

    def _writer_custom_data(self) -> dict[str, str]:
        clock = "sim_time" if self.use_sim_time else "system_time"
        return {"tdsg.recorder.stamps": f"{self.stamp_source}_{clock}"}

    def _callback(self, fn: Any) -> Any:
        """`fn(data, info)` as the subscription callback the chosen stamp source needs."""
        if self.stamp_source != "callback":
            return fn
        return lambda data: fn(data, None)

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic into the current bag."""
        with self._lock:
            return dict(self._writer.counts) if self._writer is not None else {}

    def close(self) -> None:
        """Finalise the bag (idempotent); messages arriving later are dropped."""
        with self._lock:
            if self._writer is not None:
                self._release(None)
            writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()
            total, n = sum(writer.counts.values()), len(writer.counts)
            # stdout, so it also shows after rclpy's logging is shut down
            print(f"recorder: wrote {total} messages on {n} topics to {writer.path}", flush=True)

    def on_shutdown(self) -> None:
        """Called by `nodes_common.run_node` after the executor stops (SIGINT/SIGTERM)."""
        self.close()

    # -- discovery -------------------------------------------------------------------------------
    def _skip(self, topic: str, why: str) -> None:
        if self._skipped.get(topic) != why:
            self._skipped[topic] = why
            self.get_logger().warn(f"recorder: not recording {topic}: {why}")

    def _discover(self) -> None:
        try:
            found = self.get_topic_names_and_types()
        except Exception as exc:  # a context shutting down under the timer
            self.get_logger().warn(f"recorder: graph query failed: {exc}",
                                   throttle_duration_sec=WARN_PERIOD_S)
            return
        for topic, types in found:
            if topic in self._subs:
                self._check_new_publishers(topic)
                continue
            if self.all_topics:
                if topic in SKIPPED_IN_ALL or "/_" in topic:  # hidden topics, as rosbag2 -a
                    continue
            elif topic not in self.wanted:
                continue
            if len(types) != 1:
                self._skip(topic, f"several types on the graph: {sorted(types)}")
                continue
            offered = [i.qos_profile for i in self.get_publishers_info_by_topic(topic)]
            if not offered:
                continue  # only subscribers so far; the publishers' QoS decides ours
            self._subscribe(topic, types[0], offered)

    def _subscribe(self, topic: str, msgtype: str, offered: list[QoSProfile]) -> None:
        try:
            cls = message_class(msgtype)
        except (ImportError, AttributeError, ValueError) as exc:
            self._skip(topic, f"type {msgtype} cannot be imported: {exc}")
            return
        with self._lock:
            self.subscribed[topic] = msgtype
            self._offered[topic] = offered
            try:
                if self._writer is not None:
                    self._add_to_bag(self._writer, topic)
            except ValueError as exc:  # not a Jazzy type, or a type change
                del self.subscribed[topic], self._offered[topic]
                self._skip(topic, str(exc))
                return
        qos = subscription_qos(offered, self.depth)
        self._subs[topic] = self.create_subscription(
            cls, topic, self._callback(lambda data, info, t=topic: self._on_message(t, data, info)), qos,
            raw=True)
        self.get_logger().info(
            f"recorder: recording {topic} ({msgtype}, {qos.reliability.name.lower()}, "
            f"{qos.durability.name.lower()})")

    def _check_new_publishers(self, topic: str) -> None:
        """Warn (once per publisher set) when a later publisher cannot match our subscription."""
        offered = [i.qos_profile for i in self.get_publishers_info_by_topic(topic)]
        if len(offered) <= len(self._offered[topic]):
            return
        chosen = subscription_qos(self._offered[topic], self.depth)
        for p in offered:
            if not matches(chosen, p):
                self.get_logger().warn(
                    f"recorder: a new publisher on {topic} offers {p.reliability.name.lower()}/"
                    f"{p.durability.name.lower()}, incompatible with the subscription chosen at start "
                    f"({chosen.reliability.name.lower()}/{chosen.durability.name.lower()}); "
                    "its messages are not recorded")
                break
        self._offered[topic] = offered

    # -- messages --------------------------------------------------------------------------------
    def _key(self, info: dict | None) -> int:
        """The time a message is ordered by (system clock, ns): its DDS source or reception time."""
        field = "source_timestamp" if self.stamp_source == "source" else "received_timestamp"
        t = info.get(field, 0) if info else 0
        return int(t) if t > 0 else time.time_ns()  # callback stamps, or an rmw without the field

    def _on_clock(self, data: bytes, info: dict | None) -> None:
        try:
            value = clock_ns(data)
        except struct.error:
            self.get_logger().warn("recorder: a /clock message too short to hold a time",
                                   throttle_duration_sec=WARN_PERIOD_S)
            return
        if len(self._clock_key) >= _CLOCK_HISTORY:
            del self._clock_key[: _CLOCK_HISTORY // 2], self._clock_sim[: _CLOCK_HISTORY // 2]
        self._clock_key.append(self._key(info))
        self._clock_sim.append(value)

    def _stamp(self, topic: str, data: bytes, key: int) -> int:
        if not self.use_sim_time:
            return key
        if topic == self.clock_topic:
            return clock_ns(data)
        i = bisect.bisect_right(self._clock_key, key) - 1
        return self._clock_sim[i] if i >= 0 else 0

    def _on_message(self, topic: str, data: bytes, info: dict | None = None) -> None:
        try:
            if len(data) < _CDR_HEADER:
                raise ValueError(f"{len(data)} bytes is not a CDR message")
            key = self._key(info)
            stamp = self._stamp(topic, data, key)
            with self._lock:
                if self._writer is None:
                    self.dropped += 1
                    return
                heapq.heappush(self._held, (key, next(self._seq), topic, data, stamp))
                self._newest = max(self._newest, key)
                self._release(self._newest - self._window_ns)
        except Exception as exc:  # one bad message must not stop the recording
            self._lost(topic, exc)

    def _lost(self, topic: str, exc: Exception) -> None:
        self.dropped += 1
        self.get_logger().error(
            f"recorder: message on {topic} not stored: {exc} ({self.dropped} dropped so far)",
            throttle_duration_sec=WARN_PERIOD_S)

    def _release(self, upto: int | None) -> None:
        """Write the held messages with key <= `upto` (None: all), oldest first. Holds the lock."""
        held = self._held
        while held and (upto is None or held[0][0] <= upto):
            _, _, topic, data, stamp = heapq.heappop(held)
            try:
                self._writer.write_raw(topic, data, stamp)
            except Exception as exc:  # a write error loses this message, not the recording
                self._lost(topic, exc)

    def _release_due(self) -> None:
        """Timer: write what has waited a window by the wall clock too (a stream that stopped)."""
        with self._lock:
            if self._writer is not None:
                self._release(max(self._newest, time.time_ns()) - self._window_ns)

    def _flush(self) -> None:
        try:
            with self._lock:
                if self._writer is not None:
                    close_pending_chunk(self._writer)
        except Exception as exc:
            self.get_logger().error(f"recorder: flush failed: {exc}", throttle_duration_sec=WARN_PERIOD_S)


def main(args: list[str] | None = None) -> int:
    # The plain executor: the recorder subscribes as topics appear and must never fall behind.
    return run_node(Recorder, "recorder", args, executor="single")


if __name__ == "__main__":
    sys.exit(main())
