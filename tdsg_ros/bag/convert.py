"""Bag -> dataset `.npz` (OGBench layout + metadata), streaming, with a report of what was dropped.

Long module: a quarter of it is this topic-map reference, which users read here; the code is one
streaming pass (resolve, filter channels, decode, pair, report) that shares the bag's scan state.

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
from collections.abc import Callable, Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.data import dataset
from tdsg_ros.bag.convert_out import Report, check_out, column_names, lost_with_corrupt_chunks
from tdsg_ros.bag.fields import (
    DEFAULT_MAP,
    ConvertError,
    FieldDecoder,
    Source,
    TopicMap,
    default_map,
    load_map,
    parse_map,
    typestore_for,
)
from tdsg_ros.bag.images import IMAGE_TYPES, FrameStore, ImageDecoder, image_source, take_images
from tdsg_ros.bag.namespace import detect as detect_namespace
from tdsg_ros.bag.pairing import Pairer, tstr
from tdsg_ros.bag.read import BagError, Channel, McapScanner, resolve
from tdsg_ros.topics import normalize_namespace

__all__ = [
    "DEFAULT_MAP", "ConvertError", "Report", "Source", "TopicMap", "convert", "load_map", "parse_map",
    "product_map",
]  # fmt: skip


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
    its topics by `namespace.detect`, so a bag recorded under `-r __ns:=/robot1` converts like one
    from the root).
    An `env` (or the topic map's) that contradicts the env the bag records is refused unless
    `force_env`."""
    t_start = time.perf_counter()
    out = Path(out)
    check_out(out)  # before reading the bag: a bad --out fails at once, with nothing written
    source, tm = _resolve(bag, topic_map, namespace)
    bag_name = str(source.path)
    if not force_env:
        check_env(bag_name, source, ("--env", env) if env else ("the topic map's env", tm.env))
    scanner = McapScanner(source.files, strict=strict)
    if source.metadata:  # fail fast when metadata.yaml already says a topic is absent
        listed = _listed_counts(source.metadata)
        for topic in _required(tm):
            if topic not in listed:
                raise _not_in_bag(bag_name, topic, listed)
    pairer = Pairer(tm, bag_name)
    frames = FrameStore(out.parent)
    roles: dict[int, Role] = {}
    used = _read(source, scanner, tm, pairer, progress, roles, frames)
    _check_topics(bag_name, tm, scanner, source.metadata)
    obs, act, ends = _trajectories(bag_name, tm, pairer)
    dims = [int(d or 0) for d in pairer.dims]
    obs, images, k_img, image_meta = take_images(obs, dims, roles, frames, tm)  # frame index -> frames
    report = _report(Report(out=str(out), bag=bag_name), scanner, obs, act, ends, pairer, used)
    meta = _metadata(source, tm, env, dims, int(act.shape[1]), k_img)
    if image_meta:
        meta["image"] = image_meta
    meta["report"] = {k: v for k, v in asdict(report).items() if k not in ("out", "seconds")}
    dataset.save(dataset.Dataset(obs, act, ends.astype(np.float32), meta, images), out)
    report.seconds = time.perf_counter() - t_start
    return report


def _listed_counts(metadata: dict | None) -> dict[str, int]:
    """Topic -> message count as metadata.yaml lists them (empty without metadata)."""
    return {
        t["topic_metadata"]["name"]: int(t.get("message_count", 0))
        for t in (metadata or {}).get("topics_with_message_count") or []
    }


def _required(tm: TopicMap) -> list[str]:
    """The topics a conversion cannot do without: every observation source and the command."""
    return [*(s.topic for s in tm.observation), tm.action.topic]


def _not_in_bag(bag_name: str, topic: str, topics: Iterable[str]) -> ConvertError:
    return ConvertError(
        f"{bag_name}: topic {topic} is not in the bag (topics: {', '.join(sorted(topics)) or 'none'})"
    )


def _resolve(
    bag: str | Path, topic_map: TopicMap | dict | None, namespace: str | None, camera: bool = False
) -> tuple[Any, TopicMap]:
    """The bag's files and metadata, and the topic map (the default one under the bag's namespace,
    with the camera's frames if `camera`)."""
    try:
        source = resolve(bag)
    except BagError as exc:
        raise ConvertError(str(exc)) from None
    if topic_map is None:
        ns = namespace if namespace is not None else detect_namespace(source)
        topic_map = default_map(ns, camera=camera)
    return source, topic_map if isinstance(topic_map, TopicMap) else parse_map(topic_map)


def product_map(bag: str | Path, namespace: str | None = None, camera: bool = False) -> TopicMap:
    """The default topic map (our own bags') under `namespace`, or under the bag's own (None);
    `camera`: camera/image_raw as the dataset's frames too (a `collect --camera` or camera-run bag).

    ConvertError for a bad namespace, or a bag holding several loops and no namespace given."""
    if namespace is not None:
        try:
            return parse_map(default_map(normalize_namespace(namespace), camera=camera))
        except ValueError as exc:
            raise ConvertError(f"--namespace: {exc}") from None
    return _resolve(bag, None, None, camera)[1]


Role = tuple[str, int, FieldDecoder | ImageDecoder | None]  # (role, observation source index, decoder)


def _channel_filter(
    scanner: McapScanner, tm: TopicMap, bag_name: str, roles: dict[int, Role], frames: FrameStore
) -> Callable:
    """The scanner's channel filter: keeps mapped topics, recording each one's role in `roles`."""
    obs_topics = [s.topic for s in tm.observation]
    mapped = set(obs_topics) | {tm.action.topic} | ({tm.episode} if tm.episode else set())
    stores: list[Any] = []  # the typestore, rebuilt when a channel brings a type it lacks
    image_topics: dict[str, str] = {}  # image sources seen so far

    def role_of(ch: Channel) -> Role:
        if not stores or ch.msgtype not in stores[0].types:
            stores[:] = [typestore_for(list(scanner.channels.values()))]
        if ch.topic == tm.action.topic:
            return ("action", 0, FieldDecoder(stores[0], ch, tm.action, bag_name))
        if ch.topic == tm.episode:
            return ("episode", 0, None)
        k = obs_topics.index(ch.topic)
        if ch.msgtype in IMAGE_TYPES:  # refuses an image as the primary source or a second one
            image_source(tm, {ch.topic: ch.msgtype, **image_topics}, bag_name)
            image_topics[ch.topic] = ch.msgtype
            return ("obs", k, ImageDecoder(stores[0], ch, tm.observation[k].resize, frames, bag_name))
        return ("obs", k, FieldDecoder(stores[0], ch, tm.observation[k], bag_name))

    def wanted(ch: Channel) -> bool:
        if ch.topic not in mapped:
            return False
        roles[ch.id] = role_of(ch)  # validates type and fields before any message is used
        return True

    return wanted


def _decode(dec: FieldDecoder | ImageDecoder, buf: Any, bag_name: str, t_ns: int) -> tuple[float, ...]:
    try:
        return dec(buf)
    except ConvertError:
        raise
    except Exception as exc:  # noqa: BLE001 - a message that does not decode
        raise ConvertError(
            f"{bag_name}: topic {dec.topic}: undecodable message at {tstr(t_ns)} ({exc})"
        ) from None


def _unzipper(source: Any) -> Callable[[bytes], bytes] | None:
    if not source.message_compression:
        return None
    import zstandard  # rosbag2 compression_mode: message (each payload is a zstd frame)

    return zstandard.ZstdDecompressor().decompress


def _read(
    source: Any,
    scanner: McapScanner,
    tm: TopicMap,
    pairer: Pairer,
    progress: bool,
    roles: dict[int, Role],
    frames: FrameStore,
) -> int:
    """Stream the mapped messages of the bag into `pairer` (decoders by channel into `roles`, image
    frames into `frames`); the number of messages used."""
    bag_name = str(source.path)
    wanted = _channel_filter(scanner, tm, bag_name, roles, frames)
    unzip = _unzipper(source)
    bar = None
    if progress:
        from tdsg_learning.util import progress as progress_lib

        bar = progress_lib.bar(
            total=scanner.state.bytes_total, unit="B", unit_scale=True, desc=f"convert {Path(bag_name).name}"
        )
    last_bytes = holes = used = 0  # holes: corrupt chunks skipped so far
    try:
        for batch in scanner.batches(wanted):
            if len(scanner.state.corrupt) != holes:
                holes = len(scanner.state.corrupt)
                pairer.hole()
            for t_ns, cid, buf in batch:
                role, k, dec = roles[cid]
                used += 1
                if unzip is not None:
                    try:
                        buf = unzip(buf)
                    except Exception as exc:  # noqa: BLE001 - a damaged compressed message
                        raise ConvertError(
                            f"{bag_name}: topic {scanner.channels[cid].topic}: message at {tstr(t_ns)} "
                            f"does not decompress ({exc})"
                        ) from None
                if role == "obs":
                    pairer.observation(k, _decode(dec, buf, bag_name, t_ns), t_ns)
                elif role == "action":
                    if pairer.pending:  # a command with no row waiting is not even decoded
                        pairer.command(_decode(dec, buf, bag_name, t_ns), t_ns)
                else:
                    pairer.episode()
            if bar is not None:
                bar.update(scanner.bytes_done - last_bytes)
                last_bytes = scanner.bytes_done
    except BagError as exc:
        raise ConvertError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    pairer.finish()
    return used


def _check_topics(bag_name: str, tm: TopicMap, scanner: McapScanner, metadata: dict | None) -> None:
    """After the read: every required topic was there with messages, and the episode topic named."""
    present = {ch.topic for ch in scanner.channels.values()}
    by_topic = _topic_counts(scanner)
    for topic in _required(tm):
        if topic not in present and scanner.state.corrupt:
            raise ConvertError(lost_with_corrupt_chunks(bag_name, topic, scanner.state, metadata))
        if topic not in present:
            raise _not_in_bag(bag_name, topic, present)
        if by_topic.get(topic, 0) == 0:
            raise ConvertError(f"{bag_name}: topic {topic} has no messages")
    if tm.episode and tm.episode not in present and tm.episode != DEFAULT_MAP["episode"]:
        raise ConvertError(f"{bag_name}: episode topic {tm.episode} is not in the bag")


def _topic_counts(scanner: McapScanner) -> dict[str, int]:
    return {ch.topic: scanner.message_counts.get(ch.id, 0) for ch in scanner.channels.values()}


def _trajectories(bag_name: str, tm: TopicMap, p: Pairer) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observations, actions and trajectory ends, without trajectories shorter than min_length."""
    if p.rows.traj and (not all(p.dims) or not p.act_dim):
        raise ConvertError(f"{bag_name}: an observation source or the command carries no values")
    obs, act, traj_ids, _stamps = p.rows.arrays(sum(int(d or 0) for d in p.dims), int(p.act_dim or 0))
    if obs.shape[0] == 0:
        raise ConvertError(
            f"{bag_name}: no observation could be paired with a command (dropped: {p.dropped})"
        )
    ends = np.ones(traj_ids.size, dtype=bool)
    ends[:-1] = traj_ids[1:] != traj_ids[:-1]
    if tm.min_length > 1:
        _, inverse, counts = np.unique(traj_ids, return_inverse=True, return_counts=True)
        keep = counts[inverse] >= tm.min_length
        if not keep.all():
            p.dropped[f"in trajectories shorter than {tm.min_length}"] = int((~keep).sum())
            obs, act, ends = obs[keep], act[keep], ends[keep]
        if obs.shape[0] == 0:
            raise ConvertError(f"{bag_name}: every trajectory is shorter than min_length {tm.min_length}")
    return obs, act, ends


def _report(
    report: Report,
    scanner: McapScanner,
    obs: np.ndarray,
    act: np.ndarray,
    ends: np.ndarray,
    p: Pairer,
    used: int,
) -> Report:
    report.rows = int(obs.shape[0])
    report.trajectories = int(ends.sum())
    report.obs_dim, report.act_dim = int(obs.shape[1]), int(act.shape[1])
    report.messages_read = int(sum(scanner.message_counts.values()))
    report.messages_used = used
    report.topic_counts = dict(sorted(_topic_counts(scanner).items()))
    report.dropped = p.dropped
    report.splits = p.splits
    report.truncated = scanner.state.truncated
    report.corrupt_chunks = scanner.state.corrupt_lines()
    if scanner.state.truncated:
        report.truncated_at = f"{scanner.state.truncated_file}:{scanner.state.truncated_at}"
    return report


def _metadata(
    source: Any, tm: TopicMap, env: str | None, obs_dims: list[int], act_dim: int, k_img: int | None = None
) -> dict[str, Any]:
    """The dataset's metadata: env, column names, where it came from (the report is added after).
    `k_img`: the image source, whose frame-index column is no state column."""
    obs_names, act_names = column_names(tm, obs_dims, act_dim, source.sidecar)
    if k_img is not None:
        del obs_names[sum(obs_dims[:k_img])]
    side = source.sidecar or {}
    custom = (source.metadata or {}).get("custom_data") or {}
    return {
        "format": "tdsg",
        "env": env or tm.env or side.get("env") or custom.get("tdsg.env"),
        "observation_fields": obs_names,
        "action_fields": act_names,
        "source": str(source.path),
        "source_files": [str(p) for p in source.files],
        "topic_map": tm.as_dict(),
        "collector": side.get("collector") or {k: v for k, v in custom.items()},
        "dt": side.get("dt"),
    }
