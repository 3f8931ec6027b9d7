"""Log-time order across MCAP chunks: a header-only pre-pass, and a merge when chunks overlap.

A writer may flush chunks whose log-time ranges overlap or go backwards (a recorder that buffers
per topic, a tool that rewrites a bag, messages written as they arrive from several sources). The
scanner sorts within a chunk; read in file order, such a bag still went back in time at every
chunk boundary, and the converter, which pairs each observation with the next command, kept 13
of 2,000 rows of a shuffled bag and exited 0.

`release_plan(files)` reads only record headers (9 bytes each, 32 more per chunk, 22 per bare
message; no decompression) for every unit that carries messages: each chunk with its declared
start/end log time, each message outside a chunk with its own. When every unit starts at or
after the latest end before it, file order is log-time order and the plan is None: the scanner
reads as before, chunk by chunk. Otherwise the plan maps each unit to the earliest start of all
units after it; `Merger` holds the messages read so far in a heap and releases those at or before
that time. Memory is bounded by how far the bag is out of order (a fully shuffled bag is held
whole, which any correct order needs). Equal log times keep file order, as within a chunk.
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQ")
_CHUNK_TIMES = struct.Struct("<QQ")  # a chunk body starts with its message start and end time
_MSG_TIME = struct.Struct("<HIQ")  # a message body: channel id, sequence, log time
_OP_FOOTER, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 2, 5, 6, 0x0F
_MAX_OP = 0x0F

Key = tuple[int, int]  # (index of the file in the bag, byte offset just after the unit's record)
Unit = tuple[int, int, int, int]  # (file index, end offset, start ns, end ns)


def units(files: Sequence[Path]) -> list[Unit]:
    """Every message-carrying record of the files, in file order, from its header alone.

    Stops quietly at anything the scanner itself reports (bad magic, a truncated record, an
    invalid opcode): the plan only needs the units the scanner will read."""
    out: list[Unit] = []
    for fi, path in enumerate(files):
        size = path.stat().st_size
        with path.open("rb") as f:
            if f.read(8) != MAGIC:
                continue
            offset = 8
            while True:
                rec = f.read(9)
                if len(rec) < 9:
                    break
                op, length = _REC.unpack(rec)
                end = offset + 9 + length
                if op == 0 or op > _MAX_OP or end > size or op in (_OP_DATA_END, _OP_FOOTER):
                    break
                if op == _OP_CHUNK and length >= _CHUNK_TIMES.size:
                    start_ns, end_ns = _CHUNK_TIMES.unpack(f.read(_CHUNK_TIMES.size))
                    out.append((fi, end, start_ns, end_ns))
                elif op == _OP_MESSAGE and length >= _MSG_TIME.size:
                    (_cid, _seq, t) = _MSG_TIME.unpack(f.read(_MSG_TIME.size))
                    out.append((fi, end, t, t))
                f.seek(end)
                offset = end
    return out


def release_plan(files: Sequence[Path]) -> dict[Key, int] | None:
    """None when file order is log-time order; else unit -> earliest start of the units after it."""
    found = units(files)
    latest = -1
    ordered = True
    for _fi, _end, start_ns, end_ns in found:
        if start_ns < latest:
            ordered = False
            break
        latest = max(latest, end_ns)
    if ordered:
        return None
    plan: dict[Key, int] = {}
    later = 2**64  # no unit after the last: release everything
    for fi, end, start_ns, _end_ns in reversed(found):
        plan[(fi, end)] = later
        later = min(later, start_ns)
    return plan


class LateMessage(ValueError):
    """A unit holds a message earlier than one already released: its header's start time lied."""


class Merger:
    """Messages read so far, released in (log time, file order) once no later unit can precede them."""

    def __init__(self, plan: dict[Key, int]) -> None:
        self.plan = plan
        self._heap: list[tuple[int, int, Any]] = []
        self._seq = 0  # file order: breaks ties between equal log times
        self._threshold = -1  # the release time of the last unit the plan knew
        self.held_max = 0  # most messages held at once (how far out of order the bag was)
        self._released = -1  # log time of the last message released

    def add(self, key: Key, batch: list[tuple[int, int, Any]]) -> list[tuple[int, int, Any]]:
        """Take one unit's messages; return those now safe to yield, in log-time order."""
        heap = self._heap
        for msg in batch:
            if msg[0] < self._released:
                raise LateMessage(
                    f"a message at log time {msg[0]} ns comes after messages up to {self._released} ns "
                    "were read: the chunk header's start time is later than its first message"
                )
            heapq.heappush(heap, (msg[0], self._seq, msg))
            self._seq += 1
        self.held_max = max(self.held_max, len(heap))
        # A unit the plan does not know (none should exist) keeps the last threshold: later units
        # start no earlier than that, so releasing up to it stays correct.
        self._threshold = self.plan.get(key, self._threshold)
        out = []
        while heap and heap[0][0] <= self._threshold:
            out.append(heapq.heappop(heap)[2])
        if out:
            self._released = out[-1][0]
        return out

    def rest(self) -> list[tuple[int, int, Any]]:
        """Everything still held, in order (after the last unit)."""
        out = [m for _t, _s, m in sorted(self._heap, key=lambda e: (e[0], e[1]))]
        self._heap.clear()
        return out
