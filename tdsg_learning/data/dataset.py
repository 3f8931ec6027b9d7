"""Offline datasets: one in-memory form, loaders for the formats users have.

`Dataset` holds OGBench's arrays: `observations` [N, obs_dim] float32,
`actions` [N, act_dim] float32, `terminals` [N] float32 (1 on the last step
of each trajectory; row i and i+1 are consecutive steps unless terminals[i]).

`load(path)` reads:
- our `.npz` (written by `save` / `tdsg bag convert`; metadata JSON under `metadata_json`),
- OGBench `.npz` (`observations`, `actions`, `terminals`, extra keys ignored),
- D4RL `.hdf5` (`observations`, `actions`, `terminals`, `timeouts`): a trajectory ends
  where `timeouts` or `terminals` is set, or where `next_observations` (if present) does
  not continue into the next row,
- a Minari dataset directory (`data/main_data.hdf5` with `episode_*` groups, T+1
  observations per T actions; goal-env dict observations become `observation`, prefixed
  with `achieved_goal` when the observation does not start with it, as for AntMaze's xy).
"""

from __future__ import annotations

import json
import os
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.util import atomic
from tdsg_learning.util.atomic import tmp_beside


@dataclass
class Dataset:
    """An offline dataset in OGBench's layout."""

    observations: np.ndarray  # [N, obs_dim] float32
    actions: np.ndarray  # [N, act_dim] float32
    terminals: np.ndarray  # [N] float32, 1 on the last step of each trajectory
    metadata: dict[str, Any] = field(default_factory=dict)  # env, observation_fields, source, ...
    # Camera frames beside the state columns, uint8 [N, H, W, 3] (never a float copy: 1M 64x64
    # frames are 12 GB as uint8, 49 GB as float32); None for state-only datasets.
    images: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])


def trajectory_bounds(terminals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends): first and last row index (inclusive) of every trajectory.

    A final trajectory without a terminal flag still counts (it ends at the last row).
    """
    term = np.asarray(terminals).astype(bool).copy()
    if term.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    term[-1] = True
    ends = np.flatnonzero(term)
    starts = np.concatenate([[0], ends[:-1] + 1])
    return starts.astype(np.int64), ends.astype(np.int64)


def _check(ds: Dataset, source: str) -> Dataset:
    """Shapes, dtypes and finiteness, with errors that name the file and the array."""
    obs = np.asarray(ds.observations)
    act = np.asarray(ds.actions)
    term = np.asarray(ds.terminals)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ValueError(f"{source}: observations must be a non-empty [N, obs_dim] array, got {obs.shape}")
    if act.ndim == 1:
        act = act[:, None]
    if act.ndim != 2 or act.shape[0] != obs.shape[0]:
        raise ValueError(f"{source}: actions {act.shape} do not match observations {obs.shape}")
    if term.shape != (obs.shape[0],):
        raise ValueError(f"{source}: terminals {term.shape} do not match observations {obs.shape}")
    for name, arr in (("observations", obs), ("actions", act), ("terminals", term)):
        if not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool:
            raise ValueError(f"{source}: {name} is not numeric ({arr.dtype})")
        bad = ~np.isfinite(arr.astype(np.float64, copy=False)).reshape(arr.shape[0], -1).all(axis=1)
        if bad.any():
            raise ValueError(f"{source}: {name} has NaN/Inf, first at row {int(np.argmax(bad))}")
    term = term.astype(np.float32)
    term[-1] = 1.0  # a file cut mid-trajectory: its last rows still form a trajectory
    meta = dict(ds.metadata)
    meta.setdefault("observation_fields", [f"obs[{i}]" for i in range(obs.shape[1])])
    images = ds.images
    n = obs.shape[0]
    if images is not None and not (images.dtype == np.uint8 and images.ndim == 4 and images.shape[0] == n):
        raise ValueError(f"{source}: images must be uint8 [N={n}, H, W, 3]: {images.dtype} {images.shape}")
    if images is not None and images.shape[3] != 3:
        raise ValueError(f"{source}: images must have 3 channels (rgb), got {images.shape}")
    return Dataset(obs.astype(np.float32, copy=False), act.astype(np.float32, copy=False), term, meta, images)


def save(ds: Dataset, path: str | Path) -> Path:
    """Write our `.npz` atomically (temp file in the same directory, then rename), mode 0644.

    The one writer of the format (`tdsg bag convert` and the fixtures call it); `load` is the reader.
    """
    path = Path(path)
    ds = _check(ds, f"dataset for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_beside(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                observations=ds.observations,
                actions=ds.actions,
                terminals=ds.terminals,
                metadata_json=np.array(json.dumps(ds.metadata, sort_keys=True, default=str)),
                **({} if ds.images is None else {"images": ds.images}),
            )
        os.chmod(tmp, 0o644)
        atomic.replace(tmp, path)  # fsynced before the rename
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _mapped_member(path: Path, name: str) -> np.ndarray:
    """The array `name` of an uncompressed `.npz`, memory-mapped read-only (`save` stores uncompressed):
    1M 64x64 camera frames are 12 GB, which a dataset must not need in memory. A compressed member
    (someone else's writer) is read into memory instead."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(f"{name}.npy")
        if info.compress_type != zipfile.ZIP_STORED:
            with zf.open(info) as f:
                return np.lib.format.read_array(f, allow_pickle=False)
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)  # the local file header: its name and extra lengths say where data starts
        name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
        f.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        fmt = np.lib.format
        read_header = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}
        if version not in read_header:  # a newer .npy header: read the member plainly
            with zipfile.ZipFile(path) as zf, zf.open(info) as member:
                return np.lib.format.read_array(member, allow_pickle=False)
        shape, fortran, dtype = read_header[version](f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(f"{path}: {name} holds Python objects, not numbers")
    return np.memmap(path, dtype, "r", offset, shape, order="F" if fortran else "C")


def _guess_env(text: str) -> str | None:
    m = re.search(r"(point|ant)maze[-_/]?(umaze|medium|large|giant)", text.lower())
    return f"{m.group(1)}maze-{m.group(2)}" if m else None


def _load_npz(path: Path) -> Dataset:
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            missing = {"observations", "actions", "terminals"} - keys
            if missing:
                raise ValueError(
                    f"{path}: not a dataset .npz, missing keys {sorted(missing)} (has {sorted(keys)})"
                )
            meta: dict[str, Any] = {}
            if "metadata_json" in keys:
                meta = json.loads(str(z["metadata_json"]))
                meta.setdefault("format", "tdsg")
            else:
                meta = {"format": "ogbench", "env": _guess_env(path.name), "source": str(path)}
            images = _mapped_member(path, "images") if "images" in keys else None
            return _check(Dataset(z["observations"], z["actions"], z["terminals"], meta, images), str(path))
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        # A truncated or damaged archive (a copy cut short, a full disk): BadZipFile / zlib.error
        # used to escape as a traceback, exit 1, without the file's name.
        why = f"{type(exc).__name__}: {exc}"
        raise ValueError(f"{path}: cannot read .npz, truncated or damaged ({why})") from None
    except ValueError as exc:
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: cannot read .npz ({exc})") from None


def _load_d4rl(path: Path, h5: Any) -> Dataset:
    for key in ("observations", "actions"):
        if key not in h5:
            raise ValueError(f"{path}: D4RL file lacks dataset {key!r} (has {sorted(h5.keys())})")
    obs = np.asarray(h5["observations"])
    act = np.asarray(h5["actions"])
    n = obs.shape[0]
    ends = np.zeros(n, dtype=bool)
    for key in ("timeouts", "terminals"):
        if key in h5:
            ends |= np.asarray(h5[key]).astype(bool).reshape(n)
    if "next_observations" in h5:
        nxt = np.asarray(h5["next_observations"])
        ends[:-1] |= np.any(np.abs(nxt[:-1] - obs[1:]) > 1e-6, axis=1)
    meta = {"format": "d4rl", "env": _guess_env(path.name), "source": str(path)}
    return _check(Dataset(obs, act, ends.astype(np.float32), meta), str(path))


def _minari_obs(group: Any, where: str) -> np.ndarray:
    import h5py

    item = group["observations"]
    if isinstance(item, h5py.Dataset):
        return np.asarray(item)
    if "observation" not in item:
        raise ValueError(f"{where}: dict observations without an 'observation' entry ({sorted(item.keys())})")
    obs = np.asarray(item["observation"])
    if "achieved_goal" in item:
        ag = np.asarray(item["achieved_goal"])
        if obs.shape[1] < ag.shape[1] or not np.allclose(obs[:, : ag.shape[1]], ag):
            obs = np.concatenate([ag, obs], axis=1)
    return obs


def _load_minari(path: Path, h5: Any, root: Path) -> Dataset:
    episodes = sorted((k for k in h5.keys() if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
    if not episodes:
        raise ValueError(f"{path}: Minari file has no episode_* groups")
    obs_l, act_l, term_l = [], [], []
    for name in episodes:
        g = h5[name]
        act = np.asarray(g["actions"])
        obs = _minari_obs(g, f"{path}:{name}")
        t = act.shape[0]
        if t == 0:
            continue
        if obs.shape[0] != t + 1:
            raise ValueError(f"{path}:{name}: {obs.shape[0]} observations for {t} actions (expected {t + 1})")
        obs_l.append(obs[:t])
        act_l.append(act)
        term = np.zeros(t, dtype=np.float32)
        term[-1] = 1.0
        term_l.append(term)
    if not obs_l:
        raise ValueError(f"{path}: every Minari episode is empty")
    dataset_id = str(h5.attrs.get("dataset_id", root.name))
    meta = {"format": "minari", "env": _guess_env(dataset_id), "dataset_id": dataset_id, "source": str(root)}
    data = Dataset(np.concatenate(obs_l), np.concatenate(act_l), np.concatenate(term_l), meta)
    return _check(data, str(path))


def load(path: str | Path) -> Dataset:
    """Read a dataset in any supported format (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset {path} does not exist")
    if path.is_dir():
        for cand in (path / "data" / "main_data.hdf5", path / "main_data.hdf5"):
            if cand.exists():
                import h5py

                with h5py.File(cand, "r") as h5:
                    return _load_minari(cand, h5, path)
        raise ValueError(f"{path}: a directory but not a Minari dataset (no data/main_data.hdf5)")
    if path.suffix == ".npz":
        return _load_npz(path)
    if path.suffix in (".hdf5", ".h5"):
        import h5py

        try:
            h5 = h5py.File(path, "r")
        except OSError as exc:
            raise ValueError(f"{path}: cannot read HDF5 ({exc})") from None
        with h5:
            if any(k.startswith("episode_") for k in h5.keys()):
                return _load_minari(path, h5, path.parent)
            return _load_d4rl(path, h5)
    raise ValueError(f"{path}: unknown dataset format (expected .npz, .hdf5 or a Minari directory)")
