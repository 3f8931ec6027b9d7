"""The run directory (DESIGN §6): file names, atomic writes, dataset fingerprint.

runs/NAME/
  config.json           method, env, preset, seed, resolved agent config, obs/act dims,
                        observation_fields, dataset fingerprint + path, format version
  weights.safetensors   every network of the agent, keys "<network>.<parameter>"
  anchors.npz           TDSG only: anchor dataset indices, observations and TD states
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
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdsg_learning.util.atomic import atomic_write_bytes, atomic_write_text, write_json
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


def read_json(path: Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: not found (is this a run directory?)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_beside(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def torch_save(path: Path, obj: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_beside(path)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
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
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_weights(path: Path, nets: dict[str, torch.nn.Module], required: bool = True) -> None:
    """Load `nets` (a subset of the saved networks is fine) from a safetensors file, no pickle."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no weights (training did not finish?)")
    flat = load_file(str(path))
    for name, net in nets.items():
        prefix = f"{name}."
        sd = {k[len(prefix) :]: v for k, v in flat.items() if k.startswith(prefix)}
        if not sd and required:
            raise KeyError(f"{path}: no weights for network '{name}'")
        net.load_state_dict(sd)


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
    os.replace(tmp, snap)
