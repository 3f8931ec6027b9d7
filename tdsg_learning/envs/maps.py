"""Mazes from ROS maps: a map_server YAML (+ PGM/PNG image) or a plain text grid -> a cell layout.

Env names: `pointmaze@maps/office.yaml` (or `antmaze@...`) names the maze of that map file;
`with_map("pointmaze", "maps/office.yaml")` builds the name from `--env` + `--map`.

map_server YAML (https://wiki.ros.org/map_server, nav2's format): `image` (relative to the
YAML), `resolution` (m/pixel), `origin` [x, y, yaw] (pose of the lower-left pixel; yaw must be
0), `occupied_thresh`, `free_thresh`, `negate` (0/1), `mode` (trinary|scale|raw). A pixel is
classified as map_server does: p = (255 − v)/255 (v/255 with negate), occupied if p >
occupied_thresh, free if p < free_thresh, else unknown; unknown counts as wall. Optional
`cell_size` (m, this project's key): the side of one maze cell; without it the cell is the
largest square block size that tiles the image (the gcd of every free/occupied run length).

Text grid: one line per row, `#`/`1`/`X` wall, `.`/`0` free; optional `key: value` lines
first: `cell_size` (m, default the body's), `origin` [x, y] (lower-left corner in `map`).

From either: the layout is padded with a wall ring when its border has free cells (the
origin moves out by one cell), and free cells that the largest free region cannot reach
become walls (a body could never get there). The MuJoCo maze has the body's cell size
(gymnasium-robotics fixes 1 m for the point, 4 m here for the ant); the map frame keeps the
file's origin in cells, so with 1 m cells a point maze matches the YAML's frame exactly.

Bad input raises `MapError` (a ValueError): one line naming the file and the field.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.envs.maze import MazeGeometry

MAX_CELLS = 64  # per side: beyond this an image is a pixel map, not a maze of cells
MODES = ("trinary", "scale", "raw")
WALL_CHARS, FREE_CHARS = set("#1X"), set(".0")


class MapError(ValueError):
    """A map file that cannot be a maze; the message names the file and the field."""


@dataclass(frozen=True)
class GridMap:
    """One map file as a maze layout."""

    cells: tuple[tuple[int, ...], ...]  # 1 wall / 0 free, row 0 at the top (largest y), padded
    cell_size: float | None  # metres per cell in the file's frame (None: a text grid without one)
    origin: tuple[float, float] | None  # file-frame (x, y) of the padded layout's lower-left corner
    path: Path  # the YAML or text file (absolute)
    files: tuple[Path, ...]  # every file the map consists of (YAML + image), for copies
    notes: tuple[str, ...] = ()  # what loading changed (padding, unreachable cells)

    @property
    def sha256(self) -> str:
        """Hash of the layout (cells, cell size, origin): equal for the same maze in any file."""
        text = json.dumps([self.cells, self.cell_size, self.origin], separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def geometry(self, scale: float) -> MazeGeometry:
        """The layout at the simulator's cell size `scale`; the map frame keeps the origin in cells."""
        origin = None
        if self.origin is not None:
            unit = scale / (self.cell_size or scale)
            origin = (self.origin[0] * unit, self.origin[1] * unit)
        return MazeGeometry([list(r) for r in self.cells], scale=scale, origin=origin)


def _fail(path: Path, field: str | None, why: str) -> MapError:
    return MapError(f"{path}: field '{field}': {why}" if field else f"{path}: {why}")


def _number(raw: dict, key: str, path: Path, default: Any = None) -> float:
    if key not in raw:
        if default is None:
            raise _fail(path, key, "missing (map_server YAML needs image, resolution, origin, thresholds)")
        return float(default)
    value = raw[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _fail(path, key, f"expected a finite number, got {value!r}")
    return float(value)


def read_image(path: Path, yaml_path: Path) -> np.ndarray:
    """The image as float gray values 0..255 [H, W] (colour averaged, as map_server does)."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            im.load()
            gray_modes = ("L", "I", "I;16")
            arr = np.asarray(im if im.mode in gray_modes else im.convert("RGBA"), dtype=np.float64)
    except FileNotFoundError:
        raise _fail(yaml_path, "image", f"{path} does not exist") from None
    except Exception as exc:  # PIL's UnidentifiedImageError, truncated files, ...
        raise _fail(yaml_path, "image", f"{path} cannot be read as an image: {exc}") from None
    if arr.ndim == 3:
        arr = arr[..., :3].mean(axis=2)
    if arr.size == 0:
        raise _fail(yaml_path, "image", f"{path} is empty")
    return arr


def _block_size(occ: np.ndarray) -> int:
    """The largest k such that the image is a grid of uniform k x k blocks (gcd of all run lengths)."""
    k = 0
    for grid in (occ, occ.T):
        change = np.diff(grid.astype(np.int8), axis=1) != 0
        for row, ch in zip(grid, change, strict=True):
            edges = np.concatenate([[0], np.nonzero(ch)[0] + 1, [row.size]])
            for n in np.diff(edges):
                k = math.gcd(k, int(n))
                if k == 1:
                    return 1
    return k


def _cells_from_pixels(occ: np.ndarray, k: int) -> np.ndarray:
    h, w = occ.shape
    return occ.reshape(h // k, k, w // k, k)[:, 0, :, 0]


def load_yaml(path: Path) -> GridMap:
    import yaml

    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise MapError(f"{path}: map file does not exist") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise MapError(f"{path}: not a readable YAML file: {str(exc).splitlines()[0]}") from None
    if not isinstance(raw, dict):
        raise MapError(f"{path}: expected a map_server YAML mapping (image, resolution, origin, ...)")
    if not isinstance(raw.get("image"), str) or not raw["image"]:
        raise _fail(path, "image", "missing or not a file name")
    resolution = _number(raw, "resolution", path)
    if resolution <= 0:
        raise _fail(path, "resolution", f"must be > 0 m/pixel, got {resolution}")
    origin = raw.get("origin")
    if not (isinstance(origin, list) and len(origin) in (2, 3)) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in origin
    ):
        raise _fail(path, "origin", f"expected [x, y, yaw] (numbers), got {origin!r}")
    if len(origin) == 3 and origin[2] != 0:
        raise _fail(path, "origin", f"yaw {origin[2]} is not supported: maze cells are axis-aligned (use 0)")
    occ_t, free_t = _number(raw, "occupied_thresh", path), _number(raw, "free_thresh", path)
    for key, v in (("occupied_thresh", occ_t), ("free_thresh", free_t)):
        if not 0.0 <= v <= 1.0:
            raise _fail(path, key, f"{v} is out of range [0, 1]")
    if free_t >= occ_t:
        raise _fail(path, "free_thresh", f"{free_t} must be below occupied_thresh {occ_t}")
    negate = raw.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise _fail(path, "negate", f"expected 0 or 1, got {negate!r}")
    mode = raw.get("mode", "trinary")
    if mode not in MODES:
        raise _fail(path, "mode", f"expected one of {MODES}, got {mode!r}")
    image = (path.parent / raw["image"]).resolve()
    gray = read_image(image, path)
    if mode == "raw":
        wall = gray != 0  # raw: 0 free, 100 occupied, anything else unknown
    else:
        p = gray / 255.0 if negate else (255.0 - gray) / 255.0
        wall = ~(p < free_t)  # occupied or unknown: not traversable
    cell_size = raw.get("cell_size")
    if cell_size is None:
        k = _block_size(wall)
    else:
        cs = _number(raw, "cell_size", path)
        k = round(cs / resolution)
        if k < 1 or abs(k * resolution - cs) > 1e-6 * cs:
            raise _fail(path, "cell_size", f"{cs} m is not a whole number of {resolution} m pixels")
        h, w = wall.shape
        if h % k or w % k:
            raise _fail(path, "cell_size", f"the {w}x{h} px image is not a grid of {k} px square cells")
        blocks = wall.reshape(h // k, k, w // k, k)
        mixed = np.argwhere(blocks.min(axis=(1, 3)) != blocks.max(axis=(1, 3)))
        if len(mixed):
            r, c = (int(v) for v in mixed[0])
            raise _fail(path, "cell_size", f"the image is not a grid of {k} px square cells: cell "
                        f"(row {r}, col {c}) is part free, part occupied")  # fmt: skip
    cells = _cells_from_pixels(wall, k)
    if max(cells.shape) > MAX_CELLS:
        raise _fail(path, "image", f"{image.name} is not a grid of square cells: its free/occupied runs "
                    f"share a length of only {k} px, i.e. {cells.shape[1]}x{cells.shape[0]} cells (at most "
                    f"{MAX_CELLS} per side); draw the maze in blocks or set cell_size")  # fmt: skip
    return _finish(
        cells.astype(np.int64), k * resolution, (float(origin[0]), float(origin[1])), path, (path, image)
    )


def load_text(path: Path) -> GridMap:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise MapError(f"{path}: map file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}: not a readable text grid: {exc}") from None
    header: dict[str, str] = {}
    rows: list[list[int]] = []
    for n, line in enumerate(lines, 1):
        text = line.rstrip()
        if not text:
            continue
        if ":" in text and not rows:
            key, _, value = text.partition(":")
            header[key.strip()] = value.strip()
            continue
        bad = [c for c in text if c not in WALL_CHARS | FREE_CHARS]
        if bad:
            raise MapError(f"{path}: line {n}: {bad[0]!r} is neither a wall (# 1 X) nor free (. 0)")
        if rows and len(text) != len(rows[0]):
            raise MapError(f"{path}: line {n} has {len(text)} cells, the first {len(rows[0])}: not a grid")
        rows.append([1 if c in WALL_CHARS else 0 for c in text])
    unknown = set(header) - {"cell_size", "origin"}
    if unknown:
        raise _fail(path, sorted(unknown)[0], "unknown header key (allowed: cell_size, origin)")
    if not rows:
        raise MapError(f"{path}: no grid rows")
    if max(len(rows), len(rows[0])) > MAX_CELLS:  # the cap YAML maps have: beyond it, not a maze of cells
        raise MapError(f"{path}: the grid is {len(rows[0])}x{len(rows)} cells, at most {MAX_CELLS} per side "
                       "(a maze of cells, not a pixel map)")  # fmt: skip
    cell_size = origin = None
    if "cell_size" in header:
        try:
            cell_size = float(header["cell_size"])
        except ValueError:
            raise _fail(path, "cell_size", f"expected metres, got {header['cell_size']!r}") from None
        if not (math.isfinite(cell_size) and cell_size > 0):
            raise _fail(path, "cell_size", f"must be > 0, got {header['cell_size']}")
    if "origin" in header:
        try:
            import yaml

            o = yaml.safe_load(header["origin"])
            origin = (float(o[0]), float(o[1]))
        except Exception:
            raise _fail(path, "origin", f"expected [x, y], got {header['origin']!r}") from None
    return _finish(np.array(rows, dtype=np.int64), cell_size, origin, path, (path,))


def _largest_region(free: np.ndarray) -> np.ndarray:
    """bool mask of the largest 4-connected free region (ties: the one met first, row-major)."""
    label = np.full(free.shape, -1, dtype=np.int64)
    sizes: list[int] = []
    for start in zip(*np.nonzero(free), strict=True):
        if label[start] >= 0:
            continue
        k, queue, n = len(sizes), deque([start]), 0
        label[start] = k
        while queue:
            r, c = queue.popleft()
            n += 1
            for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                if 0 <= nr < free.shape[0] and 0 <= nc < free.shape[1] and free[nr, nc] and label[nr, nc] < 0:
                    label[nr, nc] = k
                    queue.append((nr, nc))
        sizes.append(n)
    return label == int(np.argmax(sizes))


def _finish(
    cells: np.ndarray, cell_size: float | None, origin: tuple[float, float] | None, path: Path, files: tuple
) -> GridMap:
    free = cells == 0
    if not free.any():
        raise MapError(f"{path}: no free cell (every cell is occupied or unknown)")
    notes = []
    keep = _largest_region(free)
    if (free & ~keep).any():
        notes.append(f"{int((free & ~keep).sum())} free cells out of reach of the largest free region: walls")
    if int(keep.sum()) < 2:
        raise MapError(f"{path}: the maze needs at least 2 connected free cells, it has {int(keep.sum())}")
    grid = np.where(keep, 0, 1)
    if grid[0].min() == 0 or grid[-1].min() == 0 or grid[:, 0].min() == 0 or grid[:, -1].min() == 0:
        grid = np.pad(grid, 1, constant_values=1)
        notes.append("free cells on the border: a wall ring was added around the map")
        if origin is not None:
            unit = cell_size or 1.0
            origin = (origin[0] - unit, origin[1] - unit)
    cells_t = tuple(tuple(int(v) for v in row) for row in grid)
    resolved = tuple(Path(f).resolve() for f in files)
    return GridMap(cells_t, cell_size, origin, path.resolve(), resolved, tuple(notes))


_CACHE: dict[str, tuple[tuple, GridMap]] = {}  # resolved path -> (its files' versions, the map)
_CACHE_SIZE = 32


def _versions(files: tuple[Path, ...]) -> tuple | None:
    try:
        return tuple((st.st_mtime_ns, st.st_size) for st in (f.stat() for f in files))
    except OSError:
        return None


def load(path: str | Path) -> GridMap:
    """A map file (`.yaml`/`.yml`: map_server; anything else: a text grid), cached per file version.

    The cache is keyed on every file of the map (the YAML and its image wherever it lies), so a
    changed image is a changed map."""
    p = Path(path).expanduser().resolve()
    if not p.exists():
        raise MapError(f"{path}: map file does not exist")
    hit = _CACHE.get(str(p))
    if hit is not None and _versions(hit[1].files) == hit[0]:
        return hit[1]
    grid = load_yaml(p) if p.suffix.lower() in (".yaml", ".yml") else load_text(p)
    versions = _versions(grid.files)
    if versions is not None:
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[str(p)] = (versions, grid)
    return grid
