"""Where a bag's data lives: its .mcap files, metadata.yaml and tdsg.json, all checked.

`resolve(path)` (re-exported as `tdsg_ros.bag.read.resolve`) takes a bag directory (with or
without metadata.yaml: a killed recorder leaves none) or a bare `.mcap` file. Every field of
metadata.yaml and of the `tdsg collect` sidecar tdsg.json that the reader or the converter uses
is checked by type here, so a damaged or hand-edited file is one `BagError` naming the file and
the field, not a traceback later.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class BagError(Exception):
    """A bag that cannot be read as asked; the message names the file and what is wrong."""

SIDECAR = "tdsg.json"


@dataclass
class BagSource:
    """Where a bag's data lives."""

    path: Path  # what the user gave
    files: list[Path]  # .mcap files in recording order
    metadata: dict | None  # rosbag2_bagfile_information from metadata.yaml, None if missing
    sidecar: dict | None  # tdsg.json written by `tdsg collect`, None if absent
    message_compression: str = ""  # "zstd" when rosbag2 compressed each message (compression_mode: message)


def _kind(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _optional_str(meta: dict, key: str, where: Path) -> str:
    value = meta.get(key)
    if value is None:
        return ""
    if not isinstance(value, str):
        raise BagError(f"{where}: field '{key}' must be a string, got {_kind(value)} {value!r}")
    return value


def check_metadata(raw: Any, where: Path) -> dict:
    """`rosbag2_bagfile_information` of a parsed metadata.yaml, with the fields we use type-checked."""
    if not isinstance(raw, dict) or not isinstance(raw.get("rosbag2_bagfile_information"), dict):
        raise BagError(f"{where}: not a rosbag2 metadata file (no 'rosbag2_bagfile_information' mapping)")
    meta = raw["rosbag2_bagfile_information"]
    for key in ("storage_identifier", "compression_mode", "compression_format"):
        _optional_str(meta, key, where)
    paths = meta.get("relative_file_paths")
    if paths is not None and not (isinstance(paths, list) and all(isinstance(p, str) and p for p in paths)):
        raise BagError(f"{where}: field 'relative_file_paths' must be a list of file names, got {paths!r}")
    topics = meta.get("topics_with_message_count")
    if topics is not None:
        if not isinstance(topics, list):
            raise BagError(f"{where}: field 'topics_with_message_count' must be a list, got {_kind(topics)}")
        for i, t in enumerate(topics):
            field = f"topics_with_message_count[{i}]"
            tm = t.get("topic_metadata") if isinstance(t, dict) else None
            if not isinstance(tm, dict) or not isinstance(tm.get("name"), str):
                raise BagError(f"{where}: field '{field}.topic_metadata.name' must be a topic name string")
            count = t.get("message_count", 0)
            if not (isinstance(count, int) and not isinstance(count, bool) and count >= 0):
                raise BagError(
                    f"{where}: field '{field}.message_count' must be an integer >= 0, got {count!r}"
                )
    custom = meta.get("custom_data")
    if custom is not None and not isinstance(custom, dict):
        raise BagError(f"{where}: field 'custom_data' must be a mapping, got {_kind(custom)}")
    return meta


def check_sidecar(raw: Any, where: Path) -> dict:
    """tdsg.json (written by `tdsg collect`): a JSON object with the fields the converter reads."""
    if not isinstance(raw, dict):
        raise BagError(f"{where}: expected a JSON object, got {_kind(raw)}")
    env = raw.get("env")
    if env is not None and not isinstance(env, str):
        raise BagError(f"{where}: field 'env' must be a string, got {_kind(env)} {env!r}")
    for key in ("observation_fields", "action_fields"):
        v = raw.get(key)
        if v is not None and not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
            raise BagError(f"{where}: field '{key}' must be a list of strings, got {v!r}")
    dt = raw.get("dt")
    if dt is not None and not (isinstance(dt, int | float) and not isinstance(dt, bool) and dt > 0):
        raise BagError(f"{where}: field 'dt' must be a number > 0, got {dt!r}")
    collector = raw.get("collector")
    if collector is not None and not isinstance(collector, dict):
        raise BagError(f"{where}: field 'collector' must be a JSON object, got {_kind(collector)}")
    return raw


def read_sidecar(path: Path) -> dict | None:
    """The checked tdsg.json at `path`, or None when there is none."""
    if not path.exists():
        return None
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BagError(f"{path}: not a readable JSON file ({exc})") from None
    return check_sidecar(raw, path)


def resolve(path: str | Path) -> BagSource:
    """Find the .mcap files of a bag directory or a bare .mcap file."""
    import yaml

    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if path.is_file():
        if path.suffix != ".mcap":
            raise BagError(f"{path}: expected a bag directory or a .mcap file")
        return BagSource(path, [path], None, read_sidecar(path.parent / SIDECAR))
    meta = None
    meta_path = path / "metadata.yaml"
    if meta_path.exists():
        try:
            raw = yaml.safe_load(meta_path.read_text())
        except Exception as exc:  # noqa: BLE001 - any parse failure: say which file
            raise BagError(f"{meta_path}: not a rosbag2 metadata file ({exc})") from None
        meta = check_metadata(raw, meta_path)
        if meta.get("storage_identifier") not in (None, "mcap"):
            raise BagError(f"{meta_path}: storage {meta.get('storage_identifier')!r}; only mcap is supported")
        mode = meta.get("compression_mode") or ""
        fmt = meta.get("compression_format") or ""
        if mode.lower() == "file":
            raise BagError(
                f"{meta_path}: file-compressed bag ({fmt}); decompress its files first "
                "(`zstd -d` each file, fix relative_file_paths) or record with MCAP chunk compression"
            )
        if mode.lower() == "message" and fmt.lower() != "zstd":
            raise BagError(f"{meta_path}: per-message compression {fmt!r} is not supported (only zstd)")
        files = [path / p for p in meta.get("relative_file_paths") or []]
        missing = [str(p) for p in files if not p.is_file()]
        if missing:
            raise BagError(f"{meta_path}: lists files that are missing: {', '.join(missing)}")
    else:
        files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no .mcap file in this bag directory")
    sidecar = read_sidecar(path / SIDECAR)
    per_message = "zstd" if meta and (meta.get("compression_mode") or "").lower() == "message" else ""
    return BagSource(path, files, meta, sidecar, per_message)
