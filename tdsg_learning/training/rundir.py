"""The run directory (DESIGN §6): file names, atomic writes, dataset fingerprint.

runs/NAME/
  config.json           method, env, preset, seed, resolved agent config, obs/act dims,
                        observation_fields, dataset fingerprint + path, format version
  weights.safetensors   every network of the agent, keys "<network>.<parameter>"
  anchors.npz           TDSG only: anchor dataset indices, observations and TD states
  subgoal_bank.npz      TDSG ego_subgoal runs: dataset states and their TD states (ego_pool="window")
  metrics.csv           long format: stage,step,global_step,name,value,wall_s
  stages.json           per-stage summary (steps, wall time, steps/s, one-shot results)
  tb/                   TensorBoard event files (tags "<stage>/<name>")
  checkpoints/latest.pt resume point (torch.save of tensors/ints only; loaded weights_only)
  snapshots/step_N/     optional loadable copies (config, artifacts, weights) taken during training
  eval.json             written by the evaluator, not by training
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdsg_learning.util.atomic import atomic_write_bytes, atomic_write_text, write_json
from tdsg_learning.util.atomic import replace as _replace
from tdsg_learning.util.atomic import tmp_beside as _tmp_beside

__all__ = ["atomic_write_bytes", "atomic_write_text", "write_json"]  # re-exported for the trainer

FORMAT_VERSION = 1
CONFIG = "config.json"
WEIGHTS = "weights.safetensors"
ANCHORS = "anchors.npz"
METRICS = "metrics.csv"
STAGES = "stages.json"
TB = "tb"
CHECKPOINTS = "checkpoints"
SNAPSHOTS = "snapshots"  # snapshots/step_N/: loadable copies during training (bench evaluations)
LATEST = "latest.pt"
EVAL = "eval.json"


def run_started(run_dir: Path) -> bool:
    """A directory is a run once its first checkpoint (or its final weights) exists."""
    run_dir = Path(run_dir)
    return (run_dir / CHECKPOINTS / LATEST).is_file() or (run_dir / WEIGHTS).is_file()


# Temp files of atomic writes (`util.atomic.tmp_beside`: .NAME.XXXXXXXX.tmp) and snapshot
# directories being built (.step_N.tmpPID), as a writer killed before its rename leaves them.
_TEMP_FILE = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")
_TEMP_SNAPSHOT = re.compile(r"^\.step_\d+\.tmp\d+$")


def sweep_temps(run_dir: Path) -> list[str]:
    """Remove what writes killed mid-way left in a run directory; the paths removed, relative to it.

    Call it holding the run's lock (`runlock`): training's own writes cannot be in flight then.
    An evaluation may write RUN/eval*.json at the same time, so its temp files are left alone."""
    run_dir = Path(run_dir)
    gone: list[Path] = []
    for d in (run_dir, run_dir / CHECKPOINTS, run_dir / "map"):
        if d.is_dir():
            gone += [f for f in d.iterdir() if f.is_file() and _TEMP_FILE.match(f.name)
                     and not f.name.startswith(".eval")]  # fmt: skip
    if (run_dir / SNAPSHOTS).is_dir():
        for s in (run_dir / SNAPSHOTS).iterdir():
            if s.is_dir() and _TEMP_SNAPSHOT.match(s.name):
                shutil.rmtree(s, ignore_errors=True)
                gone.append(s)
    for f in gone:
        if f.is_file():
            f.unlink(missing_ok=True)
    names = [str(f.relative_to(run_dir)) for f in gone]
    if names:
        print(f"{run_dir}: removed {len(names)} temp file(s) an interrupted write left: {', '.join(names)}",
              file=sys.stderr)  # fmt: skip
    return names


def check_run_dir(run_dir: Path, resume: bool) -> bool:
    """Can training go into `run_dir`? True: resume from its checkpoint; False: start from scratch.

    A directory with config.json but no checkpoint is a start that ended before its first
    checkpoint (a crash, Ctrl-C): a plain run starts over in it, and --resume starts from scratch
    (there is nothing to resume), each with a line on stderr saying so. Temp files of writes
    killed mid-way (a SIGKILL during a checkpoint) are swept first (`sweep_temps`; the caller
    holds the run lock).
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise FileExistsError(f"{run_dir}: exists and is not a directory; choose another --out")
    if run_dir.is_dir():
        sweep_temps(run_dir)
    if (run_dir / CHECKPOINTS / LATEST).is_file():
        if not resume:
            raise FileExistsError(f"{run_dir} already holds a run (use --resume, or another --out)")
        return True
    if (run_dir / WEIGHTS).is_file():
        raise FileExistsError(
            f"{run_dir} already holds a finished run ({WEIGHTS}, no checkpoint to resume); use another --out"
        )
    if resume:
        print(f"--resume: {run_dir} has no checkpoint yet; starting from scratch", file=sys.stderr)
    elif (run_dir / CONFIG).exists():
        print(
            f"{run_dir}: an earlier start ended before its first checkpoint; starting over", file=sys.stderr
        )
    return False


def clear_unstarted(run_dir: Path) -> None:
    """Remove what a start that never reached its first checkpoint left (config, metrics, tb/)."""
    run_dir = Path(run_dir)
    if run_started(run_dir):
        raise FileExistsError(f"{run_dir} already holds a run")
    for name in (CONFIG, METRICS, STAGES):
        (run_dir / name).unlink(missing_ok=True)
    for name in (TB, CHECKPOINTS):
        if (run_dir / name).is_dir():
            shutil.rmtree(run_dir / name)


def load_checkpoint(path: Path, device: str = "cpu") -> Any:
    """`torch.load(weights_only=True)` with an error naming the file when it does not load."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - truncated zip, garbage, foreign pickle: all unreadable
        raise ValueError(f"{path}: cannot read the checkpoint ({_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def read_json(path: Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: not found (is this a run directory?)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None


def read_record(run_dir: str | Path, config_of: Callable[[str], type] | None = None) -> dict[str, Any]:
    """The checked config.json of a run directory (ValueError/FileNotFoundError naming the file).

    The run's own fields (method name, env, dims, observation fields); with `config_of` (the agents
    registry's lookup, as `tdsg_learning.agents.read_record` passes it) also the method and its config."""
    from tdsg_learning.training import config_check

    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (not a run directory)")
    return config_check.check_record(read_json(path), path, config_of)


def dataset_path(run_dir: str | Path) -> Path | None:
    """The dataset file the run's record names, if it is still there (None: moved since, or none).

    The record keeps the path as it was at training time. ValueError/OSError for a bad record."""
    path = (read_record(run_dir).get("dataset") or {}).get("path")
    return Path(path) if path and Path(path).is_file() else None


def dataset_metadata(run_dir: str | Path) -> dict[str, Any] | None:
    """The metadata embedded in the `.npz` dataset the run's record names (None: no such file).

    ValueError/OSError for a record or a file that does not read."""
    path = dataset_path(run_dir)
    if path is None:
        return None
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["metadata_json"])) if "metadata_json" in z.files else {}


def save_npz(path: Path, *, compressed: bool = False, **arrays: np.ndarray) -> None:
    """`arrays` into `path` atomically (temp file + rename); `compressed`: deflate (np.savez_compressed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_beside(path)
    try:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compressed else np.savez)(f, **arrays)
        _replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Arrays `keys` of an .npz run artifact (anchors.npz, planning.npz); errors name the file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise ValueError(f"{path}: missing arrays {missing} (has {sorted(z.files)})")
            return {k: np.asarray(z[k]) for k in keys}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: not a readable .npz file ({_first_line(exc)})") from None


def torch_save(path: Path, obj: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_beside(path)
    try:
        torch.save(obj, tmp)
        _replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_weights(path: Path, nets: dict[str, torch.nn.Module]) -> None:
    """All networks into one safetensors file, keys '<network>.<parameter>'."""
    from safetensors.torch import save_file

    tensors = {
        f"{name}.{k}": v.detach().to("cpu").contiguous().clone()
        for name, net in nets.items()
        for k, v in net.state_dict().items()
    }
    path = Path(path)
    tmp = _tmp_beside(path)
    try:
        save_file(tensors, str(tmp))
        os.chmod(tmp, 0o644)  # safetensors creates its file 0600 (also over an existing 0644 one)
        _replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_weights(path: Path, nets: dict[str, torch.nn.Module], required: bool = True) -> None:
    """Load `nets` (a subset of the saved networks is fine) from a safetensors file, no pickle."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no weights (training did not finish?)")
    try:
        flat = load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error type for a bad file
        raise ValueError(f"{path}: not a readable safetensors file ({_first_line(exc)})") from None
    for name, net in nets.items():
        prefix = f"{name}."
        sd = {k[len(prefix) :]: v for k, v in flat.items() if k.startswith(prefix)}
        if not sd and required:
            raise KeyError(f"{path}: no weights for network '{name}'")
        try:
            net.load_state_dict(sd)
        except RuntimeError as exc:  # missing/unexpected keys or shapes: not this config's networks
            raise ValueError(f"{path}: weights of network '{name}' do not fit ({_first_line(exc)})") from None


def dataset_fingerprint(observations: np.ndarray, actions: np.ndarray, terminals: np.ndarray) -> str:
    """sha256 over the arrays' shapes and bytes: identifies the training data in config.json."""
    h = hashlib.sha256()
    for a in (observations, actions, terminals):
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def export_snapshot(run_dir: Path, snap: Path, nets: dict[str, torch.nn.Module]) -> None:
    """A loadable run directory of the current weights at `snap` (config.json, .npz artifacts, weights).

    Built beside the target and renamed into place, so a snapshot directory is complete or absent.
    """
    import shutil

    run_dir, snap = Path(run_dir), Path(snap)
    tmp = snap.with_name(f".{snap.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in run_dir.iterdir():
        if f.is_file() and (f.name == CONFIG or f.suffix == ".npz"):
            shutil.copy2(f, tmp / f.name)
    save_weights(tmp / WEIGHTS, nets)
    shutil.rmtree(snap, ignore_errors=True)
    _replace(tmp, snap)
