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

    The copy is self-contained: a YAML's image sits beside the copied YAML and the copied YAML
    names it by that bare file name, whatever form (absolute, `img/x.pgm`, `../x.pgm`) the
    original used. map.json records the copies' hashes and the layout hash (checked at load).
    Returns the copy of the map file; None for named mazes."""
    if not is_map_env(env_name):
        return None
    info = describe(env_name)
    grid = maps.load(parse_name(env_name)[1])
    dest = Path(run_dir) / MAP_DIR
    dest.mkdir(parents=True, exist_ok=True)
    copies = _copies(grid)
    for name, data in copies.items():
        atomic_write_bytes(dest / name, data)
    info["files"] = {name: hashlib.sha256(data).hexdigest() for name, data in copies.items()}
    write_json(dest / RECORD, info)
    copy = dest / grid.path.name
    if maps.load(copy).sha256 != grid.sha256:  # the copy must be the same maze (a bug otherwise)
        raise ValueError(f"{copy}: the run's map copy does not reproduce the layout of {grid.path}")
    return copy


def _copies(grid: maps.GridMap) -> dict[str, bytes]:
    """File name in RUN/map/ -> content: the map file (a YAML rewritten to name its image's copy)."""
    if grid.path.suffix.lower() not in (".yaml", ".yml"):
        return {grid.path.name: grid.path.read_bytes()}
    import yaml

    image = next(f for f in grid.files if f != grid.path)
    if image.name == grid.path.name:
        raise ValueError(f"{grid.path}: the image {image} has the map file's own name; rename one")
    raw = yaml.safe_load(grid.path.read_text())
    raw["image"] = image.name
    return {grid.path.name: yaml.safe_dump(raw, sort_keys=False).encode(), image.name: image.read_bytes()}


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
    # A run recorded before copies were self-contained may name a file outside RUN/map/ (an absolute
    # image): the layout it loads now must still be the one trained on.
    layout = maps.load(copy).sha256
    if record.get("layout_sha256") not in (None, layout):
        raise ValueError(
            f"{copy}: loads a different maze than the run was trained on (layout {layout[:12]}, recorded "
            f"{record['layout_sha256'][:12]}); its image is not the copied one"
        )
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
