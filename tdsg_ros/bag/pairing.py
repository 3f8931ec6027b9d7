"""Pairing decoded bag messages into dataset rows: the state machine of `tdsg bag convert`.

The rules are those of `tdsg_ros.bag.convert`'s module docstring: one row per primary observation,
other observation sources sample-and-hold within `staleness`, each row paired with the first
command at or after it within `staleness`, and every drop or break of a trajectory counted.
Split from `convert` so that module holds the stages (resolve, read, build, write) and this one the
per-message logic, which the read loop drives message by message.
"""

from __future__ import annotations

import numpy as np

from tdsg_ros.bag.convert_out import Rows
from tdsg_ros.bag.fields import F32_MAX, ConvertError, TopicMap

Vec = tuple[float, ...]


def tstr(t_ns: int) -> str:
    """A log time as error messages name it."""
    return f"log time {t_ns} ns ({t_ns / 1e9:.6f} s)"


class Pairer:
    """Rows, trajectory ids, drops and trajectory starts built from a time-ordered message stream."""

    def __init__(self, tm: TopicMap, bag_name: str) -> None:
        self.tm = tm
        self.bag_name = bag_name
        self.obs_topics = [s.topic for s in tm.observation]
        self.n_obs = len(tm.observation)
        self.stale_ns = int(round(tm.staleness * 1e9))
        self.gap_ns = int(round(tm.gap * 1e9))
        self.held: list[tuple[int, Vec] | None] = [None] * self.n_obs  # latest sample of each source
        self.dims: list[int | None] = [None] * self.n_obs
        self.act_dim: int | None = None
        self.pending: list[tuple[int, Vec]] = []  # rows waiting for their command
        self.rows = Rows()
        self.traj = 0
        self.new_traj = True  # the next accepted row starts a trajectory
        self.cause = "start"
        self.last_primary: int | None = None
        self.dropped: dict[str, int] = {}
        self.splits: dict[str, int] = {}

    def split(self, why: str) -> None:
        if not self.new_traj:  # the first cause of a trajectory break is the one reported
            self.new_traj, self.cause = True, why

    def drop(self, reason: str, k: int = 1) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + k
        self.split("after dropped rows")

    def _drop_pending(self, reason: str) -> None:
        if self.pending:
            self.drop(reason, len(self.pending))
            self.pending.clear()

    def _size(self, n: int, k: int | None, topic: str, t_ns: int) -> None:
        """The first vector of a source fixes its size; a later one of another size is an error."""
        what, known = ("command", self.act_dim) if k is None else ("observation", self.dims[k])
        if known is None:
            if k is None:
                self.act_dim = n
            else:
                self.dims[k] = n
        elif n != known:
            raise ConvertError(
                f"{self.bag_name}: topic {topic}: {what} size changed from {known} to {n} at {tstr(t_ns)}"
            )

    def check(self, vec: Vec, k: int | None, t_ns: int) -> Vec:
        """`vec` of observation source `k` (None: the command) if its size is right and it is finite."""
        src = self.tm.action if k is None else self.tm.observation[k]
        self._size(len(vec), k, src.topic, t_ns)
        if not vec:
            return vec
        # Fast path: a finite sum means no NaN/Inf; min/max bound the float32 range.
        total = sum(vec)
        if total - total == 0.0 and -F32_MAX <= min(vec) and max(vec) <= F32_MAX:
            return vec
        arr = np.asarray(vec, dtype=np.float64)
        where = f"{self.bag_name}: topic {src.topic}"
        bad_nan = ~np.isfinite(arr)
        if bad_nan.any():
            bad = int(np.flatnonzero(bad_nan)[0])
            raise ConvertError(f"{where}: NaN/Inf in {'/'.join(src.fields)} (element {bad}) at {tstr(t_ns)}")
        over = np.abs(arr) > F32_MAX
        if over.any():
            bad = int(np.flatnonzero(over)[0])
            raise ConvertError(
                f"{where}: {'/'.join(src.fields)} element {bad} = {arr[bad]:g} overflows float32 "
                f"at {tstr(t_ns)}"
            )
        return vec

    def observation(self, k: int, vec: Vec, t_ns: int) -> None:
        """A message on observation source `k` (0: the primary, which makes a row)."""
        vec = self.check(vec, k, t_ns)
        if k:
            self.held[k] = (t_ns, vec)
            return
        # A primary observation: expire rows whose command can no longer come in time.
        pending, stale_ns = self.pending, self.stale_ns
        if pending and t_ns - pending[0][0] > stale_ns:
            keep = [p for p in pending if t_ns - p[0] <= stale_ns]
            self.drop("no command within staleness", len(pending) - len(keep))
            pending[:] = keep
        if self.last_primary is not None:
            if t_ns < self.last_primary:
                self.split("time going backwards")
            elif t_ns - self.last_primary > self.gap_ns:
                self.split("time gap")
        self.last_primary = t_ns
        parts = [vec]
        for j in range(1, self.n_obs):
            h = self.held[j]
            if h is None:
                self.drop(f"missing {self.obs_topics[j]}")
                return
            if t_ns - h[0] > stale_ns:
                self.drop(f"stale {self.obs_topics[j]}")
                return
            parts.append(h[1])
        pending.append((t_ns, vec if self.n_obs == 1 else sum(parts, ())))

    def command(self, cmd: Vec, t_ns: int) -> None:
        """A command: it completes every pending row still within staleness of it."""
        cmd = self.check(cmd, None, t_ns)
        for t_obs, obs in self.pending:
            if t_ns - t_obs > self.stale_ns:
                self.drop("no command within staleness")
                continue
            if self.new_traj:
                self.traj += 1
                self.splits[self.cause] = self.splits.get(self.cause, 0) + 1
                self.new_traj = False
            self.rows.add(obs, cmd, self.traj, t_obs)
        self.pending.clear()

    def episode(self) -> None:
        """An episode marker: the next row starts a new trajectory."""
        self.split("episode")
        self._drop_pending("no command before episode end")

    def hole(self) -> None:
        """A corrupt chunk was skipped: rows on either side of it are not consecutive."""
        self.split("corrupt chunk skipped")
        self._drop_pending("no command (corrupt chunk skipped)")
        self.last_primary = None

    def finish(self) -> None:
        self._drop_pending("no command before the end of the bag")
