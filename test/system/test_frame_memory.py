"""benchmarks/frame_memory.py: the camera dataset it writes is the state dataset's rows with a uint8 frame
each, loaded memory-mapped, and a real `tdsg train` on it reports its resident memory split into the
process's own and the mapped frames'."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def test_frames_dataset_and_training_memory(tmp_path):
    from tdsg_fixtures import maze_dataset

    from tdsg_learning.data import dataset

    states = tmp_path / "states.npz"
    dataset.save(maze_dataset("pointmaze-medium", trajectories=3, steps=120), states)
    work, out = tmp_path / "work", tmp_path / "memory.json"
    args = [sys.executable, str(REPO / "benchmarks/frame_memory.py"), "--states", str(states),
            "--frames", "300", "--steps", "3", "--batch", "8", "--work", str(work), "--out", str(out),
            "--keep"]  # fmt: skip
    proc = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "within 16 GiB: True" in proc.stdout

    frames = dataset.load(work / "frames-300.npz")
    source = dataset.load(states)
    assert isinstance(frames.images, np.memmap) and frames.images.shape == (300, 64, 64, 3)
    np.testing.assert_array_equal(frames.observations, source.observations[:300])
    assert frames.terminals[-1] and not (work / "frames.u8").exists()  # the chunk file is gone
    assert (work / "run/weights.safetensors").exists()

    got = json.loads(out.read_text())
    assert got["frames"] == 300 and got["images_memory_mapped"] and got["within_16_gib"]
    peak = got["train"]["peak_kib"]
    assert 0 < peak["RssAnon"] < peak["VmRSS"] and peak["RssFile"] > 0
    assert got["dataset_bytes"] > 300 * 64 * 64 * 3


def test_more_frames_than_rows_is_said_and_a_maze_without_camera_refused(tmp_path):
    from tdsg_fixtures import maze_dataset

    from tdsg_learning.data import dataset

    umaze = tmp_path / "umaze.npz"
    dataset.save(maze_dataset("pointmaze-umaze", trajectories=2, steps=30), umaze)
    args = [sys.executable, str(REPO / "benchmarks/frame_memory.py"), "--states", str(umaze)]
    proc = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 1 and "env 'pointmaze-umaze' has no camera env" in proc.stderr

    states = tmp_path / "states.npz"
    dataset.save(maze_dataset("pointmaze-medium", trajectories=2, steps=30), states)
    args = [sys.executable, str(REPO / "benchmarks/frame_memory.py"), "--states", str(states),
            "--frames", "1000", "--steps", "1", "--batch", "4", "--work", str(tmp_path / "w")]  # fmt: skip
    proc = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "has 60 rows: 60 frames, not 1,000" in proc.stdout
    assert not (tmp_path / "w/frames-60.npz").exists()  # removed without --keep
