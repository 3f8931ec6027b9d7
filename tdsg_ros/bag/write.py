"""Write rosbag2 bags (version 9, MCAP storage, zstd chunks) without a ROS graph.

`BagWriter` wraps rosbags' `Writer` with the Jazzy typestore and records the
QoS profile each topic's publisher offers in metadata.yaml (and in the MCAP
channel metadata), as rosbag2 Jazzy's recorder does. Memory stays bounded:
rosbags flushes a zstd chunk every 1 MiB of serialized messages.

If the writing process dies, every chunk already flushed stays readable (the
MCAP file then lacks its summary and footer and there is no metadata.yaml);
`tdsg_ros.bag.read` reads such a bag up to its last complete chunk.

Two ways in: `write(topic, msg, stamp_ns)` with message content (see
`tdsg_ros.bag.messages`) or a rosbags message object, and `write_raw(topic, cdr,
stamp_ns)` for already-serialized CDR bytes (what an rclpy subscription
created with `raw=True` delivers), used by the recorder node.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any

from tdsg_ros.bag import mcap_crc
from tdsg_ros.bag.cdr import encode_cdr, has_fast_encoder
from tdsg_ros.bag.messages import TOPICS, TopicSpec, to_rosbags

# rmw's "infinite" duration as rosbag2 Jazzy writes it in metadata.yaml.
_INFINITE = (9223372036, 854775807)
# An MCAP Message record as rosbags writes it: opcode, length, channel, sequence 0, log, publish time.
_MSG_RECORD = struct.Struct("<BQHIQQ")
_CHUNK_BYTES = 2**20  # rosbags closes a chunk beyond this many uncompressed bytes

_typestore = None


def jazzy_typestore() -> Any:
    """The rosbags typestore of ROS 2 Jazzy's message definitions (built once)."""
    global _typestore
    if _typestore is None:
        from rosbags.typesys import Stores, get_typestore

        _typestore = get_typestore(Stores.ROS2_JAZZY)
    return _typestore


def qos_of(spec: TopicSpec) -> Any:
    """The rosbags `Qos` record of a topic spec."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    try:
        reliability = QosReliability[spec.reliability.upper()]
        durability = QosDurability[spec.durability.upper()]
        history = QosHistory[spec.history.upper()]
    except KeyError as exc:
        raise ValueError(f"topic {spec.name}: unknown QoS value {exc.args[0]!r}") from None
    inf = QosTime(*_INFINITE)
    return Qos(
        history=history,
        depth=int(spec.depth),
        reliability=reliability,
        durability=durability,
        deadline=inf,
        lifespan=inf,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=inf,
        avoid_ros_namespace_conventions=False,
    )


class BagWriter:
    """A rosbag2 bag directory being written; use as a context manager.

    `topics`: TopicSpecs, or names of the default topics in `tdsg_ros.bag.messages.TOPICS`.
    More topics can be added while writing with `add_topic` (the recorder discovers them).
    Leaving the `with` block, also through an exception or Ctrl-C, finalizes the bag
    (summary, footer, metadata.yaml), so everything written so far stays usable.
    """

    def __init__(
        self,
        path: str | Path,
        topics: Iterable[TopicSpec | str] = (),
        custom_data: dict[str, str] | None = None,
        fast: bool = True,
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag output {self.path} exists already; choose a new path or delete it")
        self.typestore = jazzy_typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        # STORAGE mode = zstd-compressed MCAP chunks; metadata.yaml then says no rosbag2-level
        # compression, which is what rosbag2 writes for MCAP's own chunk compression.
        self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(str(key), str(value))
        self._writer.open()
        self.crc = mcap_crc.install(self._writer.storage)  # every chunk carries its CRC-32
        self._fast = fast and self._fast_path_ok()  # fast=False: always rosbags' own write()
        self._chunks_flushed = 0
        self._connections: dict[str, Any] = {}
        self.specs: dict[str, TopicSpec] = {}
        self.counts: dict[str, int] = {}
        for topic in topics:
            self.add_topic(topic)

    def add_topic(self, topic: TopicSpec | str) -> None:
        """Register a topic (type and offered QoS); a name must be one of the default topics."""
        if isinstance(topic, str):
            if topic not in TOPICS:
                raise ValueError(f"topic {topic!r} has no default type; pass a TopicSpec with its msgtype")
            topic = TOPICS[topic]
        if topic.name in self._connections:
            if self.specs[topic.name].msgtype != topic.msgtype:
                raise ValueError(
                    f"topic {topic.name}: already recorded as {self.specs[topic.name].msgtype}, "
                    f"not {topic.msgtype}"
                )
            return
        if topic.msgtype not in self.typestore.types:
            raise ValueError(f"topic {topic.name}: message type {topic.msgtype} is not a ROS 2 Jazzy type")
        self._connections[topic.name] = self._writer.add_connection(
            topic.name, topic.msgtype, typestore=self.typestore, offered_qos_profiles=[qos_of(topic)]
        )
        self.specs[topic.name] = topic
        self.counts[topic.name] = 0

    def _fast_path_ok(self) -> bool:
        """Can messages go straight into rosbags' pending MCAP chunk (same bytes, ~4x faster)?

        The collector writes ~5 messages per step and rosbags' per-message path dominates its
        time. The shortcut appends exactly the record rosbags would (a test compares the files
        byte for byte) and leaves chunking, indexes, summary and metadata to rosbags; with an
        unexpected rosbags layout, or a rosbags whose write methods differ from the pinned
        version's (`mcap_crc.UPSTREAM_SHA256`), it is not used.
        """
        st = self._writer.storage
        chunk = getattr(st, "chunk", None)
        return (
            type(st).__name__ == "McapWriter"
            and all(hasattr(st, a) for a in ("channel_stats", "close_chunk", "message_start_time", "bio"))
            and all(hasattr(chunk, a) for a in ("bio", "msgs", "message_start_time", "message_end_time"))
            and hasattr(self._writer, "counts")
            and hasattr(self._writer, "min_timestamp")
            and mcap_crc.upstream_unchanged()  # the rosbags whose write() this mirrors (pinned)
        )

    def _append(self, conn: Any, t: int, data: bytes | memoryview) -> None:
        if not self._fast:
            self._writer.write(conn, t, data)
            self._flush_if_chunked()
            return
        w = self._writer
        st = w.storage
        cid = conn.id
        if t < st.message_start_time:
            st.message_start_time = t
        if t > st.message_end_time:
            st.message_end_time = t
        st.channel_stats[cid] += 1
        chunk = st.chunk
        if t < chunk.message_start_time:
            chunk.message_start_time = t
        if t > chunk.message_end_time:
            chunk.message_end_time = t
        bio = chunk.bio
        chunk.msgs[cid].append((t, bio.tell()))
        bio.write(_MSG_RECORD.pack(0x05, 22 + len(data), cid, 0, t, t))
        bio.write(data)
        w.counts[cid] += 1
        if t < w.min_timestamp:
            w.min_timestamp = t
        if t > w.max_timestamp:
            w.max_timestamp = t
        if bio.tell() > _CHUNK_BYTES:
            st.close_chunk()
            st.bio.flush()  # a killed writer keeps every closed chunk

    def _flush_if_chunked(self) -> None:
        st = self._writer.storage
        n = len(getattr(st, "chunks", ()))
        if n != self._chunks_flushed and hasattr(st, "bio"):
            st.bio.flush()
            self._chunks_flushed = n

    def _connection(self, topic: str) -> Any:
        conn = self._connections.get(topic)
        if conn is None:
            raise KeyError(f"topic {topic} was not added to bag {self.path}")
        return conn

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialize and write one message (content dict or rosbags message) at log time `stamp_ns`."""
        conn = self._connection(topic)
        if isinstance(msg, dict):
            if has_fast_encoder(conn.msgtype):
                data = encode_cdr(conn.msgtype, msg)
            else:
                msg = to_rosbags(self.typestore, conn.msgtype, msg)
                data = self.typestore.serialize_cdr(msg, conn.msgtype)
        else:
            data = self.typestore.serialize_cdr(msg, conn.msgtype)
        self._append(conn, int(stamp_ns), data)
        self.counts[topic] += 1

    def write_raw(self, topic: str, cdr: bytes | memoryview, stamp_ns: int) -> None:
        """Write one already-serialized CDR message (with its 4-byte encapsulation header)."""
        conn = self._connection(topic)
        self._append(conn, int(stamp_ns), cdr)
        self.counts[topic] += 1

    def close(self) -> None:
        """Flush the last chunk and write the summary, footer and metadata.yaml."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
