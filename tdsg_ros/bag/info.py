"""`tdsg bag info`: topics, types, counts, rates, duration of a bag (read in one streaming pass).

Works on bags without metadata.yaml or summary (a killed recorder) because it
reads the records themselves; it says so when the bag is truncated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from tdsg_ros.bag.read import McapScanner, resolve


@dataclass
class TopicInfo:
    """One topic of a bag."""

    name: str  # topic name
    msgtype: str  # ROS type
    count: int  # messages
    first_ns: int | None  # first log time
    last_ns: int | None  # last log time
    qos: str  # offered QoS profiles as recorded (YAML text), "" if none

    @property
    def rate_hz(self) -> float | None:
        """Mean rate over the topic's own span; None with fewer than 2 messages."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns == self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) / 1e9)


@dataclass
class BagInfo:
    """Summary of one bag."""

    path: str  # the bag as given
    files: list[str]  # .mcap files
    size_bytes: int  # total size of the files
    has_metadata: bool  # metadata.yaml present
    complete: bool  # every file has its footer
    truncated_at: str | None  # "file:byte" where a truncated file ends
    chunks: int  # complete chunks
    message_count: int
    start_ns: int | None
    end_ns: int | None
    topics: list[TopicInfo] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)  # chunks skipped as corrupt (file, offset, times)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def _state(self) -> str:
        parts = []
        if self.truncated_at:
            parts.append(f"TRUNCATED at {self.truncated_at}: read to the last complete chunk")
        if self.corrupt:
            parts.append(f"CORRUPT: {len(self.corrupt)} chunk(s) skipped (listed below; --strict fails)")
        return "; ".join(parts) or ("complete" if self.complete else "incomplete")

    def lines(self) -> list[str]:
        out = [
            f"bag:        {self.path}",
            f"files:      {', '.join(self.files)} ({self.size_bytes / 2**20:.1f} MiB, {self.chunks} chunks)",
            f"metadata:   {'metadata.yaml' if self.has_metadata else 'none (read from the .mcap records)'}",
            f"state:      {self._state()}",
            f"messages:   {self.message_count}",
            f"duration:   {self.duration_s:.3f} s"
            + (
                f" (log time {self.start_ns / 1e9:.3f} .. {self.end_ns / 1e9:.3f} s)"
                if self.start_ns is not None
                else ""
            ),
            "topics:",
        ]
        out += [f"  corrupt chunk skipped: {c}" for c in self.corrupt]
        width = max([len(t.name) for t in self.topics] + [5])
        twidth = max([len(t.msgtype) for t in self.topics] + [4])
        for t in self.topics:
            rate = f"{t.rate_hz:10.2f} Hz" if t.rate_hz is not None else "         - Hz"
            out.append(f"  {t.name:<{width}}  {t.msgtype:<{twidth}}  {t.count:>10} msgs  {rate}")
        return out


def info(bag: str | Path, progress: bool = False, strict: bool = False) -> BagInfo:
    """Scan `bag` (directory or .mcap) and summarize it.

    `strict`: a truncated bag or a corrupt chunk is a BagError instead of a line of the summary.
    """
    source = resolve(bag)
    scanner = McapScanner(source.files, strict=strict, track_times=True)
    bar = None
    if progress:
        from tdsg_learning.util import progress as progress_lib

        bar = progress_lib.bar(total=scanner.state.bytes_total, unit="B", unit_scale=True, desc="scan")
    last = 0
    for _ in scanner.batches(lambda ch: False):
        if bar is not None:
            bar.update(scanner.bytes_done - last)
            last = scanner.bytes_done
    if bar is not None:
        bar.close()
    topics = []
    for cid, ch in sorted(scanner.channels.items()):
        first, last_t = scanner.time_ranges.get(cid, (None, None))
        topics.append(
            TopicInfo(
                ch.topic,
                ch.msgtype,
                scanner.message_counts.get(cid, 0),
                first,
                last_t,
                ch.metadata.get("offered_qos_profiles", ""),
            )
        )
    starts = [t.first_ns for t in topics if t.first_ns is not None]
    ends = [t.last_ns for t in topics if t.last_ns is not None]
    st = scanner.state
    return BagInfo(
        path=str(source.path),
        files=[str(p) for p in source.files],
        size_bytes=st.bytes_total,
        has_metadata=source.metadata is not None,
        complete=not st.truncated and not st.corrupt,
        truncated_at=f"{st.truncated_file}:{st.truncated_at}" if st.truncated else None,
        chunks=st.chunks,
        message_count=sum(t.count for t in topics),
        start_ns=min(starts) if starts else None,
        end_ns=max(ends) if ends else None,
        topics=topics,
        corrupt=st.corrupt_lines(),
    )
