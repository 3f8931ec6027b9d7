"""Bag -> dataset `.npz` (OGBench layout + metadata), streaming, with a report of what was dropped.

The topic map (YAML, or the default for bags of `tdsg collect` / the sim bridge):

```yaml
observation:                 # one or more sources, concatenated in this order
  - topic: /odom
    type: nav_msgs/msg/Odometry          # optional: fail if the bag has another type
    fields: [pose.pose.position.x, pose.pose.position.y, twist.twist.linear.x, twist.twist.linear.y]
    names: [x, y, vx, vy]                # optional column names
  - topic: /joint_states
    fields: [position, velocity]         # numeric sequences contribute all their elements
action:                      # exactly one source
  topic: /cmd_vel
  fields: [linear.x, angular.z]
episode: /tdsg/episode       # optional: every message on it starts a new trajectory
gap: 1.0                     # s: a longer pause between observations starts a new trajectory
staleness: 0.1               # s: max age of a held sample (secondary sources, the command)
min_length: 2                # trajectories shorter than this are dropped
env: pointmaze-medium        # optional: recorded in the metadata
```

Timing uses each message's log time (our recorder: send time; `tdsg collect`: sim time;
rosbag2: receive time).
The first observation source is the primary: one dataset row per message on
it. Other observation sources are sample-and-hold: their latest sample no
older than `staleness`, else the row is dropped. Each row is paired with the
first command logged at or after it, within `staleness` (in a lockstep bag
the command carries the observation's own stamp and follows it in the file).
Observations faster than commands share the next command.
A dropped row ends the trajectory it was in. Everything dropped is counted
in the report.

Bad input (missing topic, wrong type, unknown field, non-numeric field, NaN/Inf,
a vector changing size, empty or unreadable bag) raises `ConvertError` naming
the file, topic, field and the first offending log time; nothing is written.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.data import dataset
from tdsg_ros.bag.convert_out import Report, Rows, check_out, column_names, lost_with_corrupt_chunks
from tdsg_ros.bag.fields import (
    DEFAULT_MAP,
    F32_MAX,
    ConvertError,
    FieldDecoder,
    Source,
    TopicMap,
    bag_namespace,
    default_map,
    load_map,
    parse_map,
    typestore_for,
)
from tdsg_ros.bag.read import BagError, Channel, McapScanner, resolve

__all__ = ["DEFAULT_MAP", "ConvertError", "Report", "Source", "TopicMap", "convert", "load_map", "parse_map"]


def _tstr(t_ns: int) -> str:
    return f"log time {t_ns} ns ({t_ns / 1e9:.6f} s)"


def recorded_env(source: Any) -> tuple[str | None, str]:
    """The env a bag records and where: (name or None, 'tdsg.json' / 'metadata.yaml custom_data')."""
    sidecar_env = (source.sidecar or {}).get("env")
    if sidecar_env:
        return str(sidecar_env), "tdsg.json"
    custom = (source.metadata or {}).get("custom_data") or {}
    return (str(custom["tdsg.env"]), "metadata.yaml custom_data") if custom.get("tdsg.env") else (None, "")


def check_env(bag_name: str, source: Any, asked: tuple[str, str | None]) -> None:
    """ConvertError if the env asked for (flag, name) is not the env the bag records.

    An override used to win silently: a medium-maze bag became a pointmaze-large dataset and trained
    as one. Map envs agree when body and layout agree (the map file may have moved since)."""
    flag, name = asked
    recorded, where = recorded_env(source)
    if not name or not recorded:
        return
    from tdsg_learning.envs import maps, registry

    try:
        same = registry.same_env(registry.canonical(recorded), registry.canonical(name))
    except ValueError:  # the recorded map file is gone: compare with the layout hash the bag keeps
        layout = ((source.sidecar or {}).get("map") or {}).get("layout_sha256")
        try:
            same = bool(layout) and registry.is_map_env(name) and (
                registry.parse_name(name)[0] == registry.parse_name(recorded)[0]
                and maps.load(registry.parse_name(name)[1]).sha256 == layout
            )
        except ValueError as exc:
            raise ConvertError(f"{flag} {name}: {exc}") from None
    if not same:
        raise ConvertError(
            f"{bag_name}: {flag} {name} contradicts the env the bag records ({recorded}, in {where}); "
            "the dataset would train as the wrong maze. Pass --force-env to override"
        )


def convert(
    bag: str | Path,
    out: str | Path,
    topic_map: TopicMap | dict | None = None,
    env: str | None = None,
    strict: bool = False,
    progress: bool = False,
    namespace: str | None = None,
    force_env: bool = False,
) -> Report:
    """Convert `bag` (directory or .mcap) into the dataset `out` (.npz); see the module docstring.

    Without a topic map the default one is used, under `namespace` (None: the bag's own, found from
    metadata.yaml, so a bag recorded under `-r __ns:=/robot1` converts like one from the root).
    An `env` (or the topic map's) that contradicts the env the bag records is refused unless
    `force_env`."""
    t_start = time.perf_counter()
    out = Path(out)
    check_out(out)  # before reading the bag: a bad --out fails at once, with nothing written
    try:
        source = resolve(bag)
    except BagError as exc:
        raise ConvertError(str(exc)) from None
    if topic_map is None:
        if namespace is None:
            listed = [
                t["topic_metadata"]["name"]
                for t in (source.metadata or {}).get("topics_with_message_count") or []
            ]
            namespace = bag_namespace(listed)
        topic_map = default_map(namespace)
    tm = topic_map if isinstance(topic_map, TopicMap) else parse_map(topic_map)
    bag_name = str(source.path)
    if not force_env:
        check_env(bag_name, source, ("--env", env) if env else ("the topic map's env", tm.env))
    scanner = McapScanner(source.files, strict=strict)
    report = Report(out=str(out), bag=bag_name)

    obs_topics = [s.topic for s in tm.observation]
    mapped = set(obs_topics) | {tm.action.topic} | ({tm.episode} if tm.episode else set())
    store_holder: dict[str, Any] = {}
    roles: dict[int, tuple[str, int, FieldDecoder | None]] = {}  # channel id -> (role, source index, decoder)

    def role_of(ch: Channel) -> tuple[str, int, FieldDecoder | None]:
        if "store" not in store_holder:
            store_holder["store"] = typestore_for(list(scanner.channels.values()))
        store = store_holder["store"]
        if ch.msgtype not in store.types:
            store_holder["store"] = store = typestore_for(list(scanner.channels.values()))
        if ch.topic == tm.action.topic:
            return ("action", 0, FieldDecoder(store, ch, tm.action, bag_name))
        if ch.topic == tm.episode:
            return ("episode", 0, None)
        k = obs_topics.index(ch.topic)
        return ("obs", k, FieldDecoder(store, ch, tm.observation[k], bag_name))

    def wanted(ch: Channel) -> bool:
        if ch.topic not in mapped:
            return False
        roles[ch.id] = role_of(ch)  # validates type and fields before any message is used
        return True

    if source.metadata:  # fail fast when metadata.yaml already says a topic is absent or empty
        listed = {
            t["topic_metadata"]["name"]: int(t.get("message_count", 0))
            for t in source.metadata.get("topics_with_message_count") or []
        }
        for topic in [*obs_topics, tm.action.topic]:
            if topic not in listed:
                raise ConvertError(
                    f"{bag_name}: topic {topic} is not in the bag "
                    f"(topics: {', '.join(sorted(listed)) or 'none'})"
                )

    n_obs = len(tm.observation)
    stale_ns = int(round(tm.staleness * 1e9))
    gap_ns = int(round(tm.gap * 1e9))
    held: list[tuple[int, tuple[float, ...]] | None] = [None] * n_obs
    dims: list[int | None] = [None] * n_obs
    act_dim: int | None = None
    pending: list[tuple[int, tuple[float, ...]]] = []  # rows waiting for their command
    rows = Rows()
    traj = 0
    new_traj = True  # the next accepted row starts a trajectory
    cause = "start"
    last_primary: int | None = None
    dropped: dict[str, int] = {}
    splits: dict[str, int] = {}
    used = 0

    def split(why: str) -> None:
        nonlocal new_traj, cause
        if not new_traj:  # the first cause of a trajectory break is the one reported
            new_traj, cause = True, why

    def drop(reason: str, k: int = 1) -> None:
        dropped[reason] = dropped.get(reason, 0) + k
        split("after dropped rows")

    def check(vec: tuple[float, ...], k: int | None, topic: str, t_ns: int) -> tuple[float, ...]:
        nonlocal act_dim
        if k is None:
            if act_dim is None:
                act_dim = len(vec)
            elif len(vec) != act_dim:
                raise ConvertError(
                    f"{bag_name}: topic {topic}: command size changed from {act_dim} to {len(vec)} "
                    f"at {_tstr(t_ns)}"
                )
        else:
            if dims[k] is None:
                dims[k] = len(vec)
            elif len(vec) != dims[k]:
                raise ConvertError(
                    f"{bag_name}: topic {topic}: observation size changed from {dims[k]} to {len(vec)} "
                    f"at {_tstr(t_ns)}"
                )
        # Fast path: a finite sum means no NaN/Inf; min/max bound the float32 range.
        if vec:
            total = sum(vec)
            if total - total == 0.0 and -F32_MAX <= min(vec) and max(vec) <= F32_MAX:
                return vec
            arr = np.asarray(vec, dtype=np.float64)
            src = tm.action if k is None else tm.observation[k]
            bad_nan = ~np.isfinite(arr)
            if bad_nan.any():
                bad = int(np.flatnonzero(bad_nan)[0])
                raise ConvertError(
                    f"{bag_name}: topic {topic}: NaN/Inf in {'/'.join(src.fields)} (element {bad}) "
                    f"at {_tstr(t_ns)}"
                )
            over = np.abs(arr) > F32_MAX
            if over.any():
                bad = int(np.flatnonzero(over)[0])
                raise ConvertError(
                    f"{bag_name}: topic {topic}: {'/'.join(src.fields)} element {bad} = {arr[bad]:g} "
                    f"overflows float32 at {_tstr(t_ns)}"
                )
        return vec

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=scanner.state.bytes_total, unit="B", unit_scale=True, desc=f"convert {Path(bag_name).name}"
        )
    last_bytes = 0
    unzip = None
    if source.message_compression:  # rosbag2 compression_mode: message (each payload is a zstd frame)
        import zstandard

        unzip = zstandard.ZstdDecompressor().decompress
    holes = 0  # corrupt chunks skipped so far: rows on either side of one are not consecutive
    try:
        for batch in scanner.batches(wanted):
            if len(scanner.state.corrupt) != holes:
                holes = len(scanner.state.corrupt)
                split("corrupt chunk skipped")
                if pending:
                    drop("no command (corrupt chunk skipped)", len(pending))
                    pending.clear()
                last_primary = None
            for t_ns, cid, buf in batch:
                role, k, dec = roles[cid]
                used += 1
                if unzip is not None:
                    try:
                        buf = unzip(buf)
                    except Exception as exc:  # noqa: BLE001 - a damaged compressed message
                        raise ConvertError(
                            f"{bag_name}: topic {scanner.channels[cid].topic}: message at {_tstr(t_ns)} "
                            f"does not decompress ({exc})"
                        ) from None
                if role == "obs":
                    try:
                        vec = dec(buf)
                    except ConvertError:
                        raise
                    except Exception as exc:  # noqa: BLE001 - a message that does not decode
                        raise ConvertError(
                            f"{bag_name}: topic {dec.topic}: undecodable message at {_tstr(t_ns)} ({exc})"
                        ) from None
                    vec = check(vec, k, dec.topic, t_ns)
                    if k:
                        held[k] = (t_ns, vec)
                        continue
                    # A primary observation: expire rows whose command can no longer come in time.
                    if pending and t_ns - pending[0][0] > stale_ns:
                        keep = [p for p in pending if t_ns - p[0] <= stale_ns]
                        drop("no command within staleness", len(pending) - len(keep))
                        pending[:] = keep
                    if last_primary is not None:
                        if t_ns < last_primary:
                            split("time going backwards")
                        elif t_ns - last_primary > gap_ns:
                            split("time gap")
                    last_primary = t_ns
                    parts = [vec]
                    ok = True
                    for j in range(1, n_obs):
                        h = held[j]
                        if h is None:
                            drop(f"missing {obs_topics[j]}")
                            ok = False
                            break
                        if t_ns - h[0] > stale_ns:
                            drop(f"stale {obs_topics[j]}")
                            ok = False
                            break
                        parts.append(h[1])
                    if ok:
                        pending.append((t_ns, vec if n_obs == 1 else sum(parts, ())))
                elif role == "action":
                    if not pending:
                        continue
                    try:
                        cmd = dec(buf)
                    except Exception as exc:  # noqa: BLE001
                        raise ConvertError(
                            f"{bag_name}: topic {dec.topic}: undecodable message at {_tstr(t_ns)} ({exc})"
                        ) from None
                    cmd = check(cmd, None, dec.topic, t_ns)
                    for t_obs, obs in pending:
                        if t_ns - t_obs > stale_ns:
                            drop("no command within staleness")
                            continue
                        if new_traj:
                            traj += 1
                            splits[cause] = splits.get(cause, 0) + 1
                            new_traj = False
                        rows.add(obs, cmd, traj, t_obs)
                    pending.clear()
                else:  # episode marker: the next row starts a new trajectory
                    split("episode")
                    if pending:
                        drop("no command before episode end", len(pending))
                        pending.clear()
            if bar is not None:
                bar.update(scanner.bytes_done - last_bytes)
                last_bytes = scanner.bytes_done
    except BagError as exc:
        raise ConvertError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    if pending:
        drop("no command before the end of the bag", len(pending))

    by_topic = {ch.topic: scanner.message_counts.get(ch.id, 0) for ch in scanner.channels.values()}
    present = {ch.topic: ch for ch in scanner.channels.values()}
    for topic in [*obs_topics, tm.action.topic]:
        if topic not in present and scanner.state.corrupt:
            raise ConvertError(lost_with_corrupt_chunks(bag_name, topic, scanner.state, source.metadata))
        if topic not in present:
            raise ConvertError(
                f"{bag_name}: topic {topic} is not in the bag "
                f"(topics: {', '.join(sorted(present)) or 'none'})"
            )
        if by_topic.get(topic, 0) == 0:
            raise ConvertError(f"{bag_name}: topic {topic} has no messages")
    if tm.episode and tm.episode not in present and tm.episode != DEFAULT_MAP["episode"]:
        raise ConvertError(f"{bag_name}: episode topic {tm.episode} is not in the bag")

    if rows.traj and (not all(dims) or not act_dim):
        raise ConvertError(f"{bag_name}: an observation source or the command carries no values")
    obs, act, traj_ids, _stamps = rows.arrays(sum(int(d or 0) for d in dims), int(act_dim or 0))
    if obs.shape[0] == 0:
        raise ConvertError(f"{bag_name}: no observation could be paired with a command (dropped: {dropped})")
    # Trajectory ends; then drop trajectories shorter than min_length.
    ends = np.ones(traj_ids.size, dtype=bool)
    ends[:-1] = traj_ids[1:] != traj_ids[:-1]
    if tm.min_length > 1:
        _, inverse, counts = np.unique(traj_ids, return_inverse=True, return_counts=True)
        keep = counts[inverse] >= tm.min_length
        if not keep.all():
            dropped[f"in trajectories shorter than {tm.min_length}"] = int((~keep).sum())
            obs, act, ends, traj_ids = obs[keep], act[keep], ends[keep], traj_ids[keep]
        if obs.shape[0] == 0:
            raise ConvertError(f"{bag_name}: every trajectory is shorter than min_length {tm.min_length}")

    obs_dims = [int(d or 0) for d in dims]
    obs_names, act_names = column_names(tm, obs_dims, int(act_dim or 0), source.sidecar)
    custom = (source.metadata or {}).get("custom_data") or {}
    meta = {
        "format": "tdsg",
        "env": env or tm.env or (source.sidecar or {}).get("env") or custom.get("tdsg.env"),
        "observation_fields": obs_names,
        "action_fields": act_names,
        "source": bag_name,
        "source_files": [str(p) for p in source.files],
        "topic_map": tm.as_dict(),
        "collector": (source.sidecar or {}).get("collector") or {k: v for k, v in custom.items()},
        "dt": (source.sidecar or {}).get("dt"),
    }
    report.rows = int(obs.shape[0])
    report.trajectories = int(ends.sum())
    report.obs_dim, report.act_dim = int(obs.shape[1]), int(act.shape[1])
    report.messages_read = int(sum(scanner.message_counts.values()))
    report.messages_used = used
    report.topic_counts = dict(sorted(by_topic.items()))
    report.dropped = dropped
    report.splits = splits
    report.truncated = scanner.state.truncated
    report.corrupt_chunks = scanner.state.corrupt_lines()
    if scanner.state.truncated:
        report.truncated_at = f"{scanner.state.truncated_file}:{scanner.state.truncated_at}"
    meta["report"] = {k: v for k, v in asdict(report).items() if k not in ("out", "seconds")}
    dataset.save(dataset.Dataset(obs, act, ends.astype(np.float32), meta), out)
    report.seconds = time.perf_counter() - t_start
    return report
