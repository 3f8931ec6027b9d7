"""A run directory's map: the copy a run keeps of the map it was trained on, and the same-map check.

`record_in_run(run, env)` copies the map files into `RUN/map/` and writes `RUN/map/map.json`
(the source, each file's sha256, the layout hash, size, cell size, origin). Everything that
later runs the policy resolves the env through the run (`env_for_run`), so the planner, the
sim bridge of `tdsg ros eval` and `tdsg eval` simulate exactly the trained maze even if the
original file moved or changed, and `check_run_env` refuses another map with a message naming
both (a policy learns one layout; named mazes are checked only against maps).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from tdsg_learning.envs import maps
from tdsg_learning.envs.registry import canonical, is_map_env, maze_geometry, parse_name
from tdsg_learning.util.atomic import atomic_write_bytes, write_json

MAP_DIR = "map"  # RUN/map/: the copy
RECORD = "map.json"  # RUN/map/map.json


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def describe(env_name: str) -> dict[str, Any]:
    """What identifies a map env's maze: its files and their hashes, the layout hash, the geometry."""
    grid = maps.load(parse_name(env_name)[1])
    return {
        "env": canonical(env_name),
        "source": str(grid.path),
        "files": {f.name: _sha256(f) for f in grid.files},
        "layout_sha256": grid.sha256,
        "rows": len(grid.cells),
        "cols": len(grid.cells[0]),
        "cell_size": grid.cell_size,
        "origin": list(grid.origin) if grid.origin else None,
        "notes": list(grid.notes),
    }


def record_in_run(run_dir: str | Path, env_name: str) -> Path | None:
    """Copy a map env's files into RUN/map/ (atomically, file by file) and write map.json.

    Returns the copy of the map file; None for named mazes."""
    if not is_map_env(env_name):
        return None
    info = describe(env_name)
    grid = maps.load(parse_name(env_name)[1])
    dest = Path(run_dir) / MAP_DIR
    dest.mkdir(parents=True, exist_ok=True)
    for f in grid.files:
        atomic_write_bytes(dest / f.name, f.read_bytes())
    # A YAML names its image relative to itself: the copy sits next to it under the same name.
    write_json(dest / RECORD, info)
    return dest / grid.path.name


def run_record(run_dir: str | Path) -> dict[str, Any] | None:
    path = Path(run_dir) / MAP_DIR / RECORD
    return json.loads(path.read_text()) if path.is_file() else None


def env_for_run(run_dir: str | Path, env_name: str) -> str:
    """`env_name` resolved through the run: a map env whose maze the run recorded -> the run's copy.

    The copy's files must still hash as recorded (else ValueError naming the file)."""
    record = run_record(run_dir)
    if record is None or not is_map_env(env_name):
        return env_name
    dest = Path(run_dir) / MAP_DIR
    for name, digest in record["files"].items():
        f = dest / name
        if not f.is_file() or _sha256(f) != digest:
            raise ValueError(f"{f}: the run's map copy is missing or changed (recorded sha256 {digest})")
    family = env_name.split("@", 1)[0]
    copy = dest / Path(record["source"]).name
    return f"{family}@{copy}"


def check_run_env(run_dir: str | Path, run_env: str, env_name: str) -> None:
    """Raise ValueError if a run trained on `run_env` would be run on another maze `env_name`.

    Only checked when a map is involved (named mazes keep their old freedom)."""
    if not (is_map_env(run_env) or is_map_env(env_name)):
        return
    trained = env_for_run(run_dir, run_env)
    if maze_geometry(trained).maze_map != maze_geometry(env_name).maze_map:
        record = run_record(run_dir) or {}
        was = record.get("source") or trained
        raise ValueError(
            f"{run_dir} was trained on map {was} (layout {record.get('layout_sha256', '?')[:12]}), "
            f"which is not the maze of {env_name}: a policy runs only on the map it was trained on"
        )
