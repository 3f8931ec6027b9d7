"""Stream the messages of a rosbag2 MCAP bag in bounded memory, tolerating a truncated tail.

Input: a bag directory (metadata.yaml + .mcap files; metadata.yaml may be
missing when the recorder was killed) or a bare `.mcap` file.

The reader walks the MCAP records in file order, one chunk in memory at a
time, and needs neither the summary section nor the footer: a file cut off
mid-write (a killed collector or recorder) is read up to its last complete
chunk and reported as truncated. A corrupt chunk (its header declares more than
`codec.MAX_CHUNK_BYTES` uncompressed, its data does not decompress,
decompresses to the wrong size, fails its CRC-32, or holds records that do not
parse) is skipped and listed in `ScanState.corrupt` with its file,
byte offset and log-time range, like truncation; with `strict=True` it raises
`BagError` instead. Chunks with CRC 0 (bags written before the writer computed
CRCs) are read unchecked. Anything else that does not parse (bad magic, no
header record after it, unknown compression) raises `BagError` naming the
file and byte offset.

Within a chunk, messages are yielded sorted by log time (stable, so ties keep
recording order). Chunks in log-time order are yielded in file order; chunks whose time ranges
overlap or go backwards are merged into one log-time order (`tdsg_ros.bag.order`).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from tdsg_ros.bag import codec, order
from tdsg_ros.bag.source import BagError, BagSource, resolve  # noqa: F401 - read.resolve/BagError: the API

MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_DATA_END = 0x0F
_MAX_OP = 0x0F
_REC = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_HEAD = struct.Struct("<BQH")  # opcode, record length, first u16 of the body (a message's channel id)
_TIME = struct.Struct("<Q")
_CHUNK = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
_MAX_HEADER = 2**16  # a Header record holds two short strings (profile, library)


@dataclass
class Channel:
    """One MCAP channel (a rosbag2 topic connection)."""

    id: int  # MCAP channel id
    topic: str  # topic name
    msgtype: str  # ROS type name from the schema, e.g. "nav_msgs/msg/Odometry"
    message_encoding: str  # "cdr" for ROS 2
    schema_encoding: str  # "ros2msg" or "ros2idl"
    schema_text: str  # the full message definition (with dependencies)
    metadata: dict[str, str] = field(default_factory=dict)  # e.g. offered_qos_profiles


@dataclass
class ScanState:
    """What a scan found beyond the messages."""

    files: list[Path] = field(default_factory=list)  # .mcap files read, in order
    bytes_total: int = 0  # size of all files
    chunks: int = 0  # complete chunks read
    truncated: bool = False  # a file ended inside a record (no footer)
    truncated_file: Path | None = None
    truncated_at: int | None = None  # byte offset of the incomplete record
    complete: bool = True  # every file ended with footer + magic
    corrupt: list[CorruptChunk] = field(default_factory=list)  # chunks skipped as corrupt
    merged: bool = False  # chunks were out of log-time order and were merged (order.py)

    def corrupt_lines(self) -> list[str]:
        """One line per skipped chunk, for reports."""
        return [c.describe() for c in self.corrupt]


@dataclass
class CorruptChunk:
    """A chunk the scanner skipped: where it is and which log times it covered."""

    file: Path
    offset: int  # byte offset of the chunk record
    start_ns: int  # the chunk header's message start time
    end_ns: int  # ... and end time
    reason: str  # what is wrong ("CRC mismatch", "does not decompress (...)")
    # Intact data whose messages are on channels no readable record declared: the definitions
    # were in a chunk skipped before it (rosbag2 writes them into the first chunk).
    undeclared: bool = False

    def describe(self) -> str:
        return (
            f"{self.file} (chunk at byte {self.offset}, log time {self.start_ns / 1e9:.6f}"
            f"..{self.end_ns / 1e9:.6f} s): {self.reason}"
        )


def _read_str(buf: Any, pos: int, where: str) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    if end > len(buf):
        raise BagError(f"{where}: string overruns its record")
    return bytes(buf[pos:end]).decode("utf-8", errors="replace"), end


def _parse_schema(body: Any, where: str) -> tuple[int, str, str, str]:
    (sid,) = _U16.unpack_from(body, 0)
    name, pos = _read_str(body, 2, where)
    enc, pos = _read_str(body, pos, where)
    (n,) = _U32.unpack_from(body, pos)
    data = bytes(body[pos + 4 : pos + 4 + n]).decode("utf-8", errors="replace")
    return sid, name, enc, data


def _parse_channel(body: Any, where: str) -> tuple[int, int, str, str, dict[str, str]]:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, pos = _read_str(body, 4, where)
    enc, pos = _read_str(body, pos, where)
    (n,) = _U32.unpack_from(body, pos)
    pos += 4
    end = pos + n
    meta: dict[str, str] = {}
    while pos < end:
        k, pos = _read_str(body, pos, where)
        v, pos = _read_str(body, pos, where)
        meta[k] = v
    return cid, sid, topic, enc, meta


class UndeclaredChannel(BagError):
    """A message on a channel id that no record read so far declared."""


_Corrupt = codec.Corrupt  # a damaged chunk (skipped unless strict), as opposed to a non-MCAP file


class McapScanner:
    """Sequential record reader over the .mcap files of one bag."""

    def __init__(self, files: list[Path], strict: bool = False, track_times: bool = False) -> None:
        self.files = files
        self.track_times = track_times  # keep first/last log time per channel in `time_ranges`
        self.time_ranges: dict[int, list[int]] = {}
        self.strict = strict  # truncation is an error instead of the end of the data
        self.channels: dict[int, Channel] = {}
        self._schemas: dict[int, tuple[str, str, str]] = {}
        self.state = ScanState(files=list(files), bytes_total=sum(p.stat().st_size for p in files))
        self.bytes_done = 0  # bytes of all files consumed so far (for progress bars)
        self.message_counts: dict[int, int] = {}  # every message record seen, per channel id
        self._want: dict[int, bool] = {}  # channel id -> yield its messages
        self._wanted_fn: Callable[[Channel], bool] | None = None

    # -- records -----------------------------------------------------------------------------
    def _track(self, cid: int, t: int) -> None:
        r = self.time_ranges.get(cid)
        if r is None:
            self.time_ranges[cid] = [t, t]
        elif t < r[0]:
            r[0] = t
        elif t > r[1]:
            r[1] = t

    def _corrupt(self, path: Path, offset: int, start: int, end: int, reason: str, undeclared: bool) -> None:
        chunk = CorruptChunk(path, offset, start, end, reason, undeclared)
        if self.strict:
            raise BagError(f"{chunk.describe()} (corrupt chunk)")
        self.state.corrupt.append(chunk)
        self.state.complete = False

    def _truncated(self, path: Path, offset: int) -> None:
        if self.strict:
            raise BagError(f"{path}: truncated at byte {offset} (the file ends inside a record)")
        self.state.truncated = True
        self.state.complete = False
        self.state.truncated_file = path
        self.state.truncated_at = offset

    def _add_schema(self, body: Any, where: str) -> None:
        sid, name, enc, data = _parse_schema(body, where)
        self._schemas[sid] = (name, enc, data)

    def _add_channel(self, body: Any, where: str) -> Channel:
        cid, sid, topic, enc, meta = _parse_channel(body, where)
        name, senc, data = self._schemas.get(sid, ("", "", ""))
        if sid and sid not in self._schemas:
            raise BagError(f"{where}: channel {topic} refers to undeclared schema {sid}")
        chan = Channel(cid, topic, name, enc, senc, data, meta)
        old = self.channels.get(cid)
        if old is not None and (old.topic, old.msgtype) != (topic, name):
            raise BagError(f"{where}: channel id {cid} declared twice ({old.topic} and {topic})")
        self.channels[cid] = chan
        if cid not in self._want:
            self.message_counts[cid] = 0
            self._want[cid] = True if self._wanted_fn is None else bool(self._wanted_fn(chan))
        return chan

    def _messages_of(self, buf: Any, base: int, path: Path) -> list[tuple[int, int, Any]]:
        """Parse the records of one chunk body; returns (log_time, channel id, data) sorted by time.

        The hot loop of every bag read: one struct unpack per record, one more per wanted message.
        """
        out: list[tuple[int, int, Any]] = []
        append = out.append
        counts = self.message_counts
        want = self._want
        track = self.track_times
        pos, n = 0, len(buf)
        unpack_head, unpack_time = _HEAD.unpack_from, _TIME.unpack_from
        view = memoryview(buf)
        last_time, ordered = -1, True
        while pos < n:
            if pos + 11 <= n:
                op, length, cid = unpack_head(buf, pos)
            elif pos + 9 <= n:  # a record too short to be a message
                (op, length), cid = _REC.unpack_from(buf, pos), -1
            else:
                raise BagError(f"{path}: corrupt chunk at byte {base}: record header overruns the chunk")
            end = pos + 9 + length
            if end > n:
                raise BagError(f"{path}: corrupt chunk at byte {base}: record of {length} bytes overruns it")
            if op == _OP_MESSAGE:
                w = want.get(cid)
                if w is None:
                    raise UndeclaredChannel(
                        f"{path}: chunk at byte {base} has a message on undeclared channel {cid}"
                    )
                counts[cid] += 1
                if w or track:
                    (log_time,) = unpack_time(buf, pos + 15)
                    if track:
                        self._track(cid, log_time)
                    if w:
                        if log_time < last_time:
                            ordered = False
                        last_time = log_time
                        append((log_time, cid, view[pos + 31 : end]))
            elif op == _OP_SCHEMA:
                self._add_schema(view[pos + 9 : end], f"{path} (chunk at byte {base})")
            elif op == _OP_CHANNEL:
                self._add_channel(view[pos + 9 : end], f"{path} (chunk at byte {base})")
            elif op == 0 or op > _MAX_OP:
                raise BagError(f"{path}: corrupt chunk at byte {base}: invalid record opcode {op}")
            pos = end
        if not ordered:
            out.sort(key=lambda m: m[0])  # stable: equal times keep recording order
        return out

    def batches(
        self, wanted: Callable[[Channel], bool] | None = None
    ) -> Iterator[list[tuple[int, int, Any]]]:
        """Yield lists of (log_time ns, channel id, CDR bytes) chunk by chunk, in log-time order.

        Chunks whose time ranges overlap or go backwards are merged (`order`): a batch then holds
        the messages that no later chunk can precede, and `state.merged` is True.

        `wanted(channel)` filters messages (all when None); it is called once per channel,
        when the channel is declared, so it may validate and raise.
        """
        self._wanted_fn = wanted
        plan = order.release_plan(self.files)  # None: file order is log-time order (the usual case)
        merger = order.Merger(plan) if plan is not None else None
        self.state.merged = merger is not None
        files_done = 0
        for fi, path in enumerate(self.files):
            size = path.stat().st_size
            with path.open("rb") as f:
                for offset, batch in self._scan_file(f, path, size):
                    self.bytes_done = files_done + offset
                    if merger is not None:
                        try:
                            batch = merger.add((fi, offset), batch)
                        except order.LateMessage as exc:
                            raise BagError(f"{path} (record ending at byte {offset}): {exc}") from None
                    yield batch
            files_done += size
            self.bytes_done = files_done
        if merger is not None:
            yield merger.rest()

    def _scan_file(
        self, f: BinaryIO, path: Path, size: int
    ) -> Iterator[tuple[int, list[tuple[int, int, Any]]]]:
        """Yield (byte offset after the record, messages) per chunk or bare message record."""
        head = f.read(8)
        if head != MAGIC:
            if len(head) < 8 and MAGIC.startswith(head):
                self._truncated(path, 0)
                return
            hint = (
                " (an SQLite .db3 bag? only MCAP storage is supported)" if head.startswith(b"SQLite") else ""
            )
            raise BagError(f"{path}: not an MCAP file, bad magic bytes{hint}")
        offset = 8
        counts = self.message_counts
        while True:
            rec = f.read(9)
            if not rec:
                self._truncated(path, offset)  # no footer: the writer never finished
                return
            if len(rec) < 9:
                self._truncated(path, offset)
                return
            op, length = _REC.unpack(rec)
            if offset == 8 and (op != _OP_HEADER or length > _MAX_HEADER):
                # Every MCAP writer starts with a small Header record: anything else is not a bag
                # cut short but damage (or another format), which must not pass as "truncated".
                raise BagError(
                    f"{path}: not a valid MCAP file: the magic bytes are followed by "
                    f"{'a record of opcode ' + str(op) if op != _OP_HEADER else 'an oversized header'}"
                    " instead of the header record (corrupt)"
                )
            if op == 0 or op > _MAX_OP:
                raise BagError(f"{path}: corrupt at byte {offset}: invalid record opcode {op}")
            if offset + 9 + length > size:
                self._truncated(path, offset)
                return
            if op in (_OP_DATA_END, _OP_FOOTER):
                return  # the summary section follows; messages are all read
            body = f.read(length)
            where = f"{path} (byte {offset})"
            if op == _OP_CHUNK:
                batch = self._chunk(body, offset, path)
                if batch is not None:
                    self.state.chunks += 1
                    yield offset + 9 + length, batch
                else:  # skipped as corrupt: an empty batch tells the reader there is a hole here
                    yield offset + 9 + length, []
            elif op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = _MSG.unpack_from(body, 0)
                if cid not in self._want:
                    raise UndeclaredChannel(f"{where}: message on undeclared channel {cid}")
                counts[cid] += 1
                if self.track_times:
                    self._track(cid, log_time)
                if self._want[cid]:
                    yield offset + 9 + length, [(log_time, cid, memoryview(body)[22:])]
            elif op == _OP_SCHEMA:
                self._add_schema(body, where)
            elif op == _OP_CHANNEL:
                self._add_channel(body, where)
            offset += 9 + length

    def _chunk(self, body: bytes, offset: int, path: Path) -> list | None:
        """The chunk's messages, or None when it is corrupt and skipped (non-strict)."""
        where = f"{path} (chunk at byte {offset})"
        start = end = 0
        try:
            try:
                start, end, usize, crc = _CHUNK.unpack_from(body, 0)
                kind, pos = _read_str(body, _CHUNK.size, where)
                (n,) = struct.unpack_from("<Q", body, pos)
            except (struct.error, BagError):
                raise _Corrupt("corrupt chunk header") from None
            data = body[pos + 8 : pos + 8 + n]
            if len(data) != n:
                raise _Corrupt("chunk data shorter than declared")
            raw = codec.decompress(kind, data, usize, where)
            if len(raw) != usize:
                raise _Corrupt(f"chunk decompressed to {len(raw)} bytes, header says {usize}")
            if crc and zlib.crc32(raw) != crc:
                raise _Corrupt(f"CRC-32 mismatch (stored {crc:08x}, data {zlib.crc32(raw):08x})")
            counts, ranges = dict(self.message_counts), {k: list(v) for k, v in self.time_ranges.items()}
            try:
                return self._messages_of(raw, offset, path)
            except BagError as exc:  # records that do not parse: undo what the chunk counted
                self.message_counts.clear()
                self.message_counts.update(counts)
                self.time_ranges = ranges
                reason = str(exc).removeprefix(f"{path}: ")
                undeclared = isinstance(exc, UndeclaredChannel)
                if undeclared and self.state.corrupt:
                    reason += " (declared in a corrupt chunk skipped before it)"
                raise _Corrupt(reason, undeclared) from None
        except _Corrupt as exc:
            self._corrupt(path, offset, start, end, str(exc), exc.undeclared)
            return None
