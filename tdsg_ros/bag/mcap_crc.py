"""MCAP chunks with their CRC-32: rosbags writes `uncompressed_crc = 0` ("not computed").

With CRC 0 a reader cannot tell a damaged chunk from a good one: 16 flipped bytes inside a
zstd chunk decompressed fine and turned an observation (0.44, 0.29) into (-9.9, -14.7). MCAP's
Chunk record carries the CRC-32 of the uncompressed records; `install(storage)` makes rosbags'
`McapWriter` fill it in by replacing that one writer's `close_chunk` with `close_chunk`
below: rosbags' own method (rosbags 0.11.9) with the CRC computed, byte for byte the same
otherwise (a test compares the files). Everything that closes chunks goes through the instance
attribute: rosbags' `write` and `close`, `BagWriter`'s fast path and the recorder's periodic
flush. `tdsg_ros.bag.read` verifies the CRC.

`zlib.crc32` is MCAP's CRC (CRC-32/ISO-HDLC, as in zip and PNG).

The copy is pinned: rosbags offers no public way to write the CRC, so `requirements.txt` pins
the rosbags that was checked (`TESTED_ROSBAGS`), and `UPSTREAM_SHA256` holds the SHA-256 of the
source of each rosbags method this package mirrors: `close_chunk` (copied here) and the two
`write` methods whose record `BagWriter`'s fast path appends itself. When another rosbags is
installed and any of them differs, `install` leaves rosbags' own method in place (chunks with
CRC 0, still valid MCAP that the reader accepts) and warns once; `upstream_unchanged` says so
for the fast path too, and `test/system/test_pinned_surfaces.py` fails, naming the method.
"""

from __future__ import annotations

import functools
import types
import zlib
from collections import defaultdict
from io import BytesIO
from typing import Any

from tdsg_ros import pinned

_REQUIRED = ("chunk", "bio", "chunks", "compression", "compressor", "close_chunk")
_CHUNK_FIELDS = ("bio", "msgs", "message_start_time", "message_end_time")

TESTED_ROSBAGS = "0.11.9"  # the version requirements.txt pins
# `module:qualname` -> SHA-256 of its source in TESTED_ROSBAGS (`tdsg_ros.pinned`).
UPSTREAM_SHA256 = {
    "rosbags.rosbag2.storage_mcap:McapWriter.close_chunk": (
        "faf624d27f70a5e8fcc45f5a8581692b83f346e2d59a47bf816c60b2d0ef6f5a"
    ),
    "rosbags.rosbag2.storage_mcap:McapWriter.write": (
        "845bd07d48b08bba2c30f7727d3fd21f6078f13b41e4d95fd58795859eb2db41"
    ),
    "rosbags.rosbag2.writer:Writer.write": "726401bcefa08971e60b2154e11535c9d1a4ddf98633364ea948300866f5f5b5",
}


def changed_upstream() -> list[str]:
    """The mirrored rosbags methods whose installed source differs from the tested one."""
    return pinned.changed(UPSTREAM_SHA256)


@functools.cache
def upstream_unchanged() -> bool:
    """Is the installed rosbags' code the code the copies here were checked against? (once per process)"""
    changed = changed_upstream()
    if changed:
        fallback = "bags are written with rosbags' own code (chunk CRC 0, the slower write path)"
        pinned.warn_changed("rosbags", TESTED_ROSBAGS, changed, fallback, "tdsg_ros/bag/mcap_crc.py")
    return not changed


def supported(storage: Any) -> bool:
    """Is `storage` rosbags' McapWriter with the members `close_chunk` relies on?"""
    return (
        type(storage).__name__ == "McapWriter"
        and all(hasattr(storage, a) for a in _REQUIRED)
        and all(hasattr(storage.chunk, a) for a in _CHUNK_FIELDS)
        and upstream_unchanged()
    )


def install(storage: Any) -> bool:
    """Make `storage` (a rosbags McapWriter) write chunk CRCs; False (no change) for another layout."""
    if not supported(storage):
        return False
    storage.close_chunk = types.MethodType(close_chunk, storage)
    return True


def close_chunk(self: Any) -> None:
    """rosbags' `McapWriter.close_chunk` with `uncompressed_crc` = CRC-32 of the chunk's records.

    Copied from rosbags 0.11.9 (`UPSTREAM_SHA256` pins its source); only the CRC line differs."""
    from rosbags.rosbag2.storage_mcap import (
        PendingChunk,
        write_record,
        write_string,
        write_uint16,
        write_uint32,
        write_uint64,
    )

    pending = self.chunk
    raw = pending.bio.getvalue()
    rec = BytesIO()
    write_uint64(rec, pending.message_start_time)
    write_uint64(rec, pending.message_end_time)
    write_uint64(rec, pending.bio.tell())
    write_uint32(rec, zlib.crc32(raw))  # rosbags writes 0 here
    compressed = self.compressor(raw)
    write_string(rec, self.compression)
    write_uint64(rec, len(compressed))
    rec.write(compressed)

    chunk_start = self.bio.tell()
    write_record(self.bio, 0x06, rec)
    chunk_end = self.bio.tell()

    offsets: list[tuple[int, int]] = []
    for cid, msgs in pending.msgs.items():
        offsets.append((cid, self.bio.tell()))
        rec = BytesIO()
        write_uint16(rec, cid)
        write_uint32(rec, len(msgs) * 16)
        for ts, offset in msgs:
            write_uint64(rec, ts)
            write_uint64(rec, offset)
        write_record(self.bio, 0x07, rec)

    rec = BytesIO()
    write_uint64(rec, pending.message_start_time)
    write_uint64(rec, pending.message_end_time)
    write_uint64(rec, chunk_start)
    write_uint64(rec, chunk_end - chunk_start)
    write_uint32(rec, len(offsets) * 10)
    for cid, offset in offsets:
        write_uint16(rec, cid)
        write_uint64(rec, offset)
    write_uint64(rec, self.bio.tell() - chunk_end)
    write_string(rec, self.compression)
    write_uint64(rec, len(compressed))
    write_uint64(rec, pending.bio.tell())
    self.chunks.append(rec)

    self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
