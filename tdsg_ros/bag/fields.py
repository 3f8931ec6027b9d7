"""Topic maps and field decoding for `tdsg bag convert`.

A topic map names the observation sources (topic + dotted field paths, primary
first), the single action source, the episode topic and the timing limits (see
`tdsg_ros.bag.convert` for the format). Field paths are checked against the
message definitions before any message is read; `FieldDecoder` turns one
message's CDR bytes into a tuple of floats (a struct-only fast path for
Float64/Float32MultiArray `data`, rosbags' deserializer otherwise). A source of type
sensor_msgs/Image or CompressedImage is an image source, decoded by `tdsg_ros.bag.images`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_ros import topics as T
from tdsg_ros.bag.read import Channel


def default_map(namespace: str = "/", camera: bool = False) -> dict[str, Any]:
    """The topic map of our own bags; `namespace` for a graph recorded under `-r __ns:=/robot1`;
    `camera`: with the sim camera's camera/image_raw as the image source (config/bag_map_camera.yaml)."""
    image = [{"topic": T.CAMERA_IMAGE.resolve(namespace), "type": T.CAMERA_IMAGE.msgtype}] if camera else []
    return {
        "observation": [
            {"topic": T.OBSERVATION.resolve(namespace), "type": T.OBSERVATION.msgtype, "fields": ["data"]},
            *image,
        ],
        "action": {"topic": T.COMMAND.resolve(namespace), "type": T.COMMAND.msgtype, "fields": ["data"]},
        "episode": T.EPISODE.resolve(namespace),
        "gap": 1.0,
        "staleness": 0.1,
        "min_length": 2,
    }


DEFAULT_MAP: dict[str, Any] = default_map()
_MAP_KEYS = {"observation", "action", "episode", "gap", "staleness", "min_length", "env"}
_SOURCE_KEYS = {"topic", "type", "fields", "field", "names", "resize"}
_NUMERIC = {
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
    "float32", "float64",
}  # fmt: skip


class ConvertError(Exception):
    """Bad input for the converter; the message names the file/topic/field (and log time)."""


@dataclass
class Source:
    """One topic feeding observation columns or the action."""

    topic: str  # topic name
    fields: list[str]  # dotted field paths inside the message
    msgtype: str | None = None  # expected type (checked against the bag) or None
    names: list[str] | None = None  # column names, defaults to "topic:field[i]"
    resize: list[int] | None = None  # image sources (bag.images): frames resized to [H, W]


@dataclass
class TopicMap:
    """A parsed topic map (see the module docstring)."""

    observation: list[Source]  # primary first
    action: Source
    episode: str | None = None  # topic whose messages split trajectories
    gap: float = 1.0  # seconds
    staleness: float = 0.1  # seconds
    min_length: int = 2  # rows
    env: str | None = None  # environment name for the metadata

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- topic map -------------------------------------------------------------------------------------
def _source(raw: Any, where: str) -> Source:
    if not isinstance(raw, dict) or "topic" not in raw:
        raise ConvertError(f"{where}: each source needs at least 'topic' (got {raw!r})")
    unknown = set(raw) - _SOURCE_KEYS
    if unknown:
        raise ConvertError(f"{where}: unknown keys {sorted(unknown)} (allowed: {sorted(_SOURCE_KEYS)})")
    fields = raw.get("fields", raw.get("field", ["data"]))
    if isinstance(fields, str):
        fields = [fields]
    if not isinstance(fields, list) or not fields or not all(isinstance(f, str) and f for f in fields):
        raise ConvertError(f"{where}: 'fields' must be a list of field paths (got {fields!r})")
    topic, msgtype, names = raw["topic"], raw.get("type"), raw.get("names")
    if not (isinstance(topic, str) and topic):
        raise ConvertError(f"{where}: 'topic' must be a topic name, got {topic!r}")
    if msgtype is not None and not (isinstance(msgtype, str) and msgtype):
        raise ConvertError(f"{where}: 'type' must be a message type like std_msgs/msg/Float64MultiArray")
    if names is not None and not (isinstance(names, list) and all(isinstance(n, str) and n for n in names)):
        raise ConvertError(f"{where}: 'names' must be a list of column names, got {names!r}")
    resize = raw.get("resize")
    if resize is not None and not (
        isinstance(resize, list) and len(resize) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 4096 for v in resize)
    ):  # fmt: skip
        raise ConvertError(f"{where}: 'resize' must be [height, width] in pixels, got {resize!r}")
    return Source(topic, list(fields), msgtype, list(names) if names else None, resize)


def _number(raw: dict[str, Any], key: str, default: float, where: str, integer: bool = False) -> float:
    """A number of the map (YAML int or float; not a string, not a bool, finite)."""
    value = raw.get(key, default)
    ok = isinstance(value, int if integer else int | float) and not isinstance(value, bool)
    if not ok or not np.isfinite(value):
        kind = "an integer" if integer else "a number"
        raise ConvertError(f"{where}: '{key}' must be {kind}, got {value!r}")
    return float(value)


def parse_map(raw: dict[str, Any] | None, where: str = "topic map") -> TopicMap:
    """Validate a topic map dict (None: the default map for our own bags)."""
    raw = DEFAULT_MAP if raw is None else raw
    if not isinstance(raw, dict):
        raise ConvertError(f"{where}: expected a mapping at the top level")
    unknown = set(raw) - _MAP_KEYS
    if unknown:
        raise ConvertError(f"{where}: unknown keys {sorted(unknown)} (allowed: {sorted(_MAP_KEYS)})")
    for key in ("observation", "action"):
        if key not in raw:
            raise ConvertError(f"{where}: missing '{key}'")
    obs_raw = raw["observation"]
    obs_raw = obs_raw if isinstance(obs_raw, list) else [obs_raw]
    if not obs_raw:
        raise ConvertError(f"{where}: 'observation' lists no source")
    act_raw = raw["action"]
    if isinstance(act_raw, list):
        if len(act_raw) != 1:
            raise ConvertError(f"{where}: 'action' must be exactly one source")
        act_raw = act_raw[0]
    for key in ("episode", "env"):
        if raw.get(key) is not None and not (isinstance(raw[key], str) and raw[key]):
            raise ConvertError(f"{where}: '{key}' must be a name (string), got {raw[key]!r}")
    tm = TopicMap(
        observation=[_source(s, f"{where}: observation[{i}]") for i, s in enumerate(obs_raw)],
        action=_source(act_raw, f"{where}: action"),
        episode=raw.get("episode"),
        gap=_number(raw, "gap", 1.0, where),
        staleness=_number(raw, "staleness", 0.1, where),
        min_length=int(_number(raw, "min_length", 2, where, integer=True)),
        env=raw.get("env"),
    )
    topics = [s.topic for s in tm.observation]
    if len(set(topics)) != len(topics):
        raise ConvertError(f"{where}: a topic appears twice in 'observation'; list all its fields once")
    if tm.action.topic in topics:
        raise ConvertError(f"{where}: {tm.action.topic} is both an observation and the action topic")
    for key, bad, need in (("gap", tm.gap <= 0, "> 0"), ("staleness", tm.staleness < 0, ">= 0"),
                           ("min_length", tm.min_length < 1, ">= 1")):  # fmt: skip
        if bad:
            raise ConvertError(f"{where}: '{key}' = {getattr(tm, key):g}: must be {need}")
    return tm


def load_map(path: str | Path) -> TopicMap:
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConvertError(f"{path}: cannot read topic map ({exc})") from None
    return parse_map(raw, str(path))


# -- field decoding --------------------------------------------------------------------------------
def typestore_for(channels: list[Channel]) -> Any:
    """Jazzy's types plus any type the bag defines that Jazzy lacks (from the MCAP schemas)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    extra: dict = {}
    for ch in channels:
        if ch.msgtype in store.types or ch.schema_encoding != "ros2msg":
            continue
        # ros2msg schemas: the main definition, then "MSG: pkg/Name" sections split by '=' lines.
        parts = [p.strip() for p in ch.schema_text.split("=" * 80)]
        extra.update(get_types_from_msg(parts[0], ch.msgtype))
        for part in parts[1:]:
            head, _, body = part.partition("\n")
            if head.startswith("MSG: "):
                name = head[5:].strip()
                if "/msg/" not in name:
                    name = name.replace("/", "/msg/", 1)
                extra.update(get_types_from_msg(body, name))
    if extra:
        store.register(extra)
    return store


def check_field(store: Any, msgtype: str, path: str, where: str) -> str:
    """Check that `path` names a numeric field (scalar, array or sequence); returns its kind."""
    cur = msgtype
    parts = path.split(".")
    for i, name in enumerate(parts):
        if cur not in store.fielddefs:
            raise ConvertError(f"{where}: type {cur} is unknown to the decoder")
        fields = dict(store.fielddefs[cur][1])
        if name not in fields:
            raise ConvertError(
                f"{where}: field {path!r} does not exist in {msgtype} ({cur} has {', '.join(sorted(fields))})"
            )
        node, spec = fields[name]
        last = i == len(parts) - 1
        if node == 2:  # nested message
            if last:
                raise ConvertError(f"{where}: field {path!r} is a {spec} message, not a number; name a leaf")
            cur = spec
            continue
        if not last:
            raise ConvertError(f"{where}: field {path!r}: {'.'.join(parts[: i + 1])} has no sub-fields")
        if node == 1:
            if spec[0] not in _NUMERIC:
                raise ConvertError(f"{where}: field {path!r} is {spec[0]}, not numeric")
            return "scalar"
        if node in (3, 4):  # array / sequence
            inner_node, inner = spec[0]
            if inner_node != 1 or inner[0] not in _NUMERIC:
                raise ConvertError(f"{where}: field {path!r} is a sequence of non-numbers")
            return "vector"
    raise ConvertError(f"{where}: empty field path")


_U32 = struct.Struct("<I")
F32_MAX = float(np.finfo(np.float32).max)


def _fast_multiarray(code: str) -> Callable[[Any], tuple[float, ...]]:
    """Decode `data` of a little-endian Float64/Float32MultiArray without building the message."""
    size = struct.calcsize(code)
    unpack_u32 = _U32.unpack_from
    formats: dict[int, struct.Struct] = {}

    def decode(buf: Any) -> tuple[float, ...]:
        if buf[1] != 1:
            raise ValueError("big-endian CDR")
        (ndim,) = unpack_u32(buf, 4)
        pos = 8
        for _ in range(ndim):
            (n,) = unpack_u32(buf, pos)
            pos += 4 + n
            pos += -(pos - 4) % 4
            pos += 8  # size, stride
        pos += 4  # data_offset
        (count,) = unpack_u32(buf, pos)
        pos += 4
        if count:
            pos += -(pos - 4) % size
        fmt = formats.get(count)
        if fmt is None:
            fmt = formats[count] = struct.Struct(f"<{count}{code}")
        return fmt.unpack_from(buf, pos)

    return decode


class FieldDecoder:
    """message bytes -> float64 vector of the mapped fields of one topic."""

    def __init__(self, store: Any, channel: Channel, src: Source, bag: str) -> None:
        self.topic = src.topic
        where = f"{bag}: topic {src.topic} ({channel.msgtype})"
        if src.msgtype and src.msgtype != channel.msgtype:
            raise ConvertError(
                f"{bag}: topic {src.topic} has type {channel.msgtype}, the map expects {src.msgtype}"
            )
        if channel.message_encoding != "cdr":
            raise ConvertError(f"{where}: message encoding {channel.message_encoding!r}, expected cdr")
        self.kinds = [check_field(store, channel.msgtype, f, where) for f in src.fields]
        self.msgtype = channel.msgtype
        self.store = store
        self.getters = [f.split(".") for f in src.fields]
        self.fast = None
        if src.fields == ["data"] and channel.msgtype in (
            "std_msgs/msg/Float64MultiArray",
            "std_msgs/msg/Float32MultiArray",
        ):
            self.fast = _fast_multiarray("d" if "64" in channel.msgtype else "f")

    def __call__(self, buf: Any) -> tuple[float, ...]:
        if self.fast is not None:
            try:
                return self.fast(buf)
            except (ValueError, IndexError):
                pass  # unusual encoding: fall back to the generic decoder
        msg = self.store.deserialize_cdr(bytes(buf), self.msgtype)
        out: list[float] = []
        for path, kind in zip(self.getters, self.kinds, strict=True):
            v = msg
            for name in path:
                v = getattr(v, name)
            if kind == "vector":
                out.extend(np.asarray(v, dtype=np.float64).ravel().tolist())
            else:
                out.append(float(v))
        return tuple(out)
