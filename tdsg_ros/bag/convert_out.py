"""What `tdsg bag convert` writes: the row buffer, column names, the report, the --out check, and
the error for topics lost with corrupt chunks.

Split from `tdsg_ros.bag.convert` (which re-exports `Report`), so that module holds the
conversion itself.
"""

from __future__ import annotations

import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tdsg_learning.util.atomic import tmp_beside
from tdsg_ros import topics as T
from tdsg_ros.bag.fields import ConvertError, Source, TopicMap

if TYPE_CHECKING:
    from tdsg_ros.bag.read import ScanState


@dataclass
class Report:
    """What a conversion did."""

    out: str  # dataset written
    bag: str  # bag read
    rows: int = 0  # dataset rows
    trajectories: int = 0
    obs_dim: int = 0
    act_dim: int = 0
    messages_read: int = 0  # every message record in the bag
    messages_used: int = 0  # messages on mapped topics
    topic_counts: dict[str, int] = field(default_factory=dict)  # messages per topic in the bag
    dropped: dict[str, int] = field(default_factory=dict)  # dropped rows by reason
    splits: dict[str, int] = field(default_factory=dict)  # trajectory starts by cause
    truncated: bool = False  # the bag ended mid-write; read up to its last complete chunk
    truncated_at: str | None = None  # "file:byte" of the incomplete record
    corrupt_chunks: list[str] = field(default_factory=list)  # skipped chunks: file, offset, time range
    seconds: float = 0.0  # wall time

    def lines(self) -> list[str]:
        out = [
            f"{self.rows} rows in {self.trajectories} trajectories (obs_dim {self.obs_dim}, "
            f"act_dim {self.act_dim}) from {self.messages_read} messages in {self.seconds:.1f} s "
            f"({self.messages_read / max(self.seconds, 1e-9):,.0f} msg/s)",
        ]
        if self.dropped:
            out.append("dropped rows: " + ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())))
        if self.splits:
            out.append("trajectory starts: " + ", ".join(f"{k} {v}" for k, v in sorted(self.splits.items())))
        if self.truncated:
            out.append(f"bag is truncated at {self.truncated_at}: read up to the last complete chunk")
        if self.corrupt_chunks:
            out.append(
                f"{len(self.corrupt_chunks)} corrupt chunk(s) skipped "
                "(each ends a trajectory; --strict fails):"
            )
            out += [f"  {c}" for c in self.corrupt_chunks]
        return out


class Rows:
    """Output rows as flat float32 / int64 arrays (4 bytes per value, amortized growth)."""

    def __init__(self) -> None:
        self.obs = array.array("f")
        self.act = array.array("f")
        self.traj = array.array("q")
        self.stamp = array.array("q")

    def add(self, obs: tuple[float, ...], act: tuple[float, ...], traj: int, t_ns: int) -> None:
        self.obs.extend(obs)  # double -> float: the same round-to-nearest cast as numpy's astype
        self.act.extend(act)
        self.traj.append(traj)
        self.stamp.append(t_ns)

    def arrays(self, obs_dim: int, act_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n = len(self.traj)
        obs = (
            np.frombuffer(self.obs, np.float32).reshape(n, obs_dim)
            if n
            else np.zeros((0, obs_dim), np.float32)
        )
        act = (
            np.frombuffer(self.act, np.float32).reshape(n, act_dim)
            if n
            else np.zeros((0, act_dim), np.float32)
        )
        return obs, act, np.frombuffer(self.traj, np.int64), np.frombuffer(self.stamp, np.int64)


def column_names(tm: TopicMap, dims: list[int], act_dim: int, sidecar: dict | None) -> tuple[list, list]:
    def names(src: Source, n: int, default: list[str] | None) -> list[str]:
        if src.names and len(src.names) == n:
            return list(src.names)
        if default and len(default) == n:
            return list(default)
        if len(src.fields) == n:
            return [f"{src.topic}:{f}" for f in src.fields]
        return [f"{src.topic}:{src.fields[0] if len(src.fields) == 1 else 'fields'}[{i}]" for i in range(n)]

    side = sidecar or {}
    obs_names: list[str] = []
    for k, (src, n) in enumerate(zip(tm.observation, dims, strict=True)):
        default = (
            side.get("observation_fields") if k == 0 and src.topic.endswith(T.OBSERVATION.name) else None
        )
        obs_names += names(src, n, default)
    act_names = names(
        tm.action, act_dim, side.get("action_fields") if tm.action.topic.endswith(T.COMMAND.name) else None
    )
    return obs_names, act_names


def check_out(out: Path) -> None:
    """The dataset path can be written: ends in .npz, is no directory, its directory is writable."""
    if out.is_dir():
        raise ConvertError(f"--out {out}: is a directory; give the path of the .npz file to write")
    if out.suffix != ".npz":
        raise ConvertError(f"--out {out}: a dataset file must end in .npz (the loader goes by the suffix)")
    where = out.parent
    while not where.exists() and where != where.parent:
        where = where.parent  # dataset.save creates the missing directories below this one
    if not where.is_dir():
        raise ConvertError(f"--out {out}: {where} is not a directory")
    try:
        tmp_beside(where / out.name).unlink()
    except OSError as exc:
        raise ConvertError(f"--out {out}: cannot write in {where} ({exc.strerror})") from None


def lost_with_corrupt_chunks(bag_name: str, topic: str, state: ScanState, metadata: dict | None) -> str:
    """Why a topic is missing from a bag with corrupt chunks: it is the damage, not the recording.

    rosbag2 writes the schema and channel records into the first chunk, so damage there also makes
    every later chunk unreadable (messages on channels nothing declares): saying "not in the bag"
    would send the user looking for a recording mistake."""
    undeclared = [c for c in state.corrupt if c.undeclared]
    listed = {
        t["topic_metadata"]["name"]: t.get("message_count")
        for t in (metadata or {}).get("topics_with_message_count") or []
    }
    evidence = []
    if topic in listed:
        evidence.append(f"metadata.yaml lists {topic} with {listed[topic]} messages")
    if undeclared:
        evidence.append(
            f"{len(undeclared)} intact chunk(s) hold messages on channels no readable record declares"
        )
    if evidence:
        lost = (
            "the channel definitions (schema and channel records) were lost with the corrupt chunk(s) "
            f"that held them ({'; '.join(evidence)})"
        )
    else:
        lost = "its channel definition may have been lost with them"
    skipped = len(state.corrupt)
    return (
        f"{bag_name}: topic {topic} cannot be read: {skipped} corrupt chunk(s) skipped and {lost}. "
        f"Corrupt chunks: {'; '.join(state.corrupt_lines())}. Nothing was written"
    )
