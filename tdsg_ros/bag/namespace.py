"""The namespace a product bag's loop was recorded under, for `tdsg bag convert` without `--map`.

A recorder started under `-r __ns:=/robot1` (or `tdsg ros up --namespace /robot1`) stores
`/robot1/tdsg/observation`, `/robot1/tdsg/command`, ...; the default topic map must then be the
one of that namespace. The topics are read from metadata.yaml when there is one, else from the
MCAP files themselves: their summary section (a finished file), else the channel records in the
data section (a recorder killed before it wrote either), else, for writers that put channel
records inside chunks, a pass over every chunk.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

from tdsg_ros import topics as T
from tdsg_ros.bag.fields import ConvertError
from tdsg_ros.bag.read import (
    _OP_CHANNEL,
    _OP_DATA_END,
    _OP_FOOTER,
    _REC,
    MAGIC,
    BagError,
    McapScanner,
    _parse_channel,
)

_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc


def loop_namespaces(topics: list[str]) -> list[str]:
    """Every namespace NS with an `NS/tdsg/observation` topic in `topics` ('/' for the root one)."""
    suffix = "/" + T.OBSERVATION.node_name
    found = {t[: -len(suffix)] or "/" for t in topics if t.endswith(suffix)}
    return sorted(found)


def _summary_topics(f: Any, size: int) -> list[str] | None:
    """The channel topics of a finished file's summary section; None when it has none."""
    tail = _FOOTER.size + len(MAGIC)
    if size < len(MAGIC) * 2 + tail:
        return None
    f.seek(size - tail)
    raw = f.read(tail)
    if raw[-len(MAGIC) :] != MAGIC:
        return None  # no footer: the writer never finished
    op, _length, start, _offsets, _crc = _FOOTER.unpack_from(raw, 0)
    if op != _OP_FOOTER or start == 0 or start >= size:
        return None
    f.seek(start)
    return _channel_records(f, size - tail)


def _channel_records(f: Any, end: int) -> list[str]:
    """Topics of the channel records from f's position to `end`, stepping over chunk bodies."""
    topics: list[str] = []
    pos = f.tell()
    while pos + _REC.size <= end:
        head = f.read(_REC.size)
        if len(head) < _REC.size:
            break
        op, length = _REC.unpack(head)
        if op in (_OP_DATA_END, _OP_FOOTER) or pos + _REC.size + length > end:
            break  # the end of the data, or a record cut off by a killed writer
        if op == _OP_CHANNEL:
            topics.append(_parse_channel(f.read(length), str(f.name))[2])
        else:
            f.seek(length, 1)
        pos += _REC.size + length
    return topics


def bag_topics(files: list[Path]) -> list[str]:
    """The channel topics of the MCAP files, read as cheaply as each file allows (see the module)."""
    topics: list[str] = []
    for path in files:
        size = path.stat().st_size
        with path.open("rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise BagError(f"{path}: not an MCAP file, bad magic bytes")
            found = _summary_topics(f, size)
            if found is None:
                f.seek(len(MAGIC))
                found = _channel_records(f, size)
        topics += found
    if topics:
        return topics
    scanner = McapScanner(files)  # channels only inside chunks: read them all, keeping no message
    for _ in scanner.batches(lambda ch: False):
        pass
    return [ch.topic for ch in scanner.channels.values()]


def detect(source: Any) -> str:
    """The namespace of the one loop in the bag `source` (a `read.BagSource`); '/' when none is found
    (the root map then names the topic that is missing). Several loops: ConvertError asking for
    `--namespace`, since pairing one robot's observations with another's commands is silent garbage."""
    meta = (source.metadata or {}).get("topics_with_message_count") or []
    listed = [t["topic_metadata"]["name"] for t in meta]
    try:
        topics = listed or bag_topics(list(source.files))
    except BagError as exc:
        raise ConvertError(str(exc)) from None
    found = loop_namespaces(topics)
    if len(found) > 1:
        raise ConvertError(
            f"{source.path}: the bag holds the loops of namespaces {', '.join(found)}; "
            "pass --namespace NS to convert one"
        )
    return found[0] if found else "/"
