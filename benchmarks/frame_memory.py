"""Resident memory of training on a 1M-frame 64x64 camera dataset (issue 32: within 16 GB).

    .venv/bin/python benchmarks/frame_memory.py --states data/pointmaze-medium-navigate.npz \
        --work /tmp/frame-memory --out docs/results/frame-memory/frame_memory.json

A state dataset's rows (the navigate set: 1,001,000) each get a 64x64x3 uint8 frame, and the
result is saved with `dataset.save`, the writer `tdsg bag convert --camera` uses. The frames are
random pixels, written chunk by chunk into a memory-mapped file first: memory and I/O do not
depend on what the pixels show, and rendering a million frames would take the better part of an
hour of CPU. Then `tdsg train` (GCBC on the frames, the `small` encoder, on the camera env of the
states' maze) runs in a child process
while this script samples the child's /proc status every 0.2 s:
- RssAnon: the process's own memory (networks, batches, Python): what must not grow with N;
- RssFile: pages of the memory-mapped frames the batches have touched, bounded by the file
  (the kernel may drop them under pressure: they are page cache, not a copy);
- VmRSS = their sum (+ shared), the figure `top` shows.
It needs 2 x 12 GB of disk under --work (the chunk file is deleted once the dataset is written).
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tdsg_learning.data import dataset
from tdsg_learning.envs import registry
from tdsg_learning.util import atomic, hardware

FRAME = (64, 64, 3)  # envs.camera's default 64x64 view
CHUNK = 16_384  # frames written per chunk (192 MiB)
STATUS_FIELDS = ("VmRSS", "RssAnon", "RssFile", "RssShmem")


def write_frames(states: dataset.Dataset, work: Path, n: int, seed: int) -> tuple[Path, float]:
    """`states`' first n rows with a random frame each, saved as one uncompressed `.npz`."""
    work.mkdir(parents=True, exist_ok=True)
    raw = work / "frames.u8"
    frames = np.memmap(raw, np.uint8, "w+", shape=(n, *FRAME))
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for lo in range(0, n, CHUNK):
        hi = min(n, lo + CHUNK)
        frames[lo:hi] = rng.integers(0, 256, size=(hi - lo, *FRAME), dtype=np.uint8)
    frames.flush()
    terminals = states.terminals[:n].copy()
    terminals[-1] = True  # the cut ends a trajectory
    meta = dict(states.metadata, image={"shape": list(FRAME), "source": "benchmarks/frame_memory.py"})
    ds = dataset.Dataset(states.observations[:n], states.actions[:n], terminals, meta, frames)
    out = dataset.save(ds, work / f"frames-{n}.npz")
    del frames
    raw.unlink()
    return out, time.perf_counter() - t0


def _tree(pid: int) -> list[int]:
    """pid and its descendants (the trainer may start workers)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
    return out


def _status_kib(pid: int) -> dict[str, int]:
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return {}
    got = {}
    for line in lines:
        key, _, value = line.partition(":")
        if key in STATUS_FIELDS:
            got[key] = int(value.split()[0])
    return got


def train_and_watch(data: Path, env: str, work: Path, steps: int, batch: int, encoder: str) -> dict:
    cmd = [
        sys.executable, "-m", "tdsg_ros.cli", "train", "--dataset", str(data), "--env", env,
        "--method", "gcbc", "--preset", "cpu-steps",
        "--set", f'encoder="{encoder}"', "--set", f"batch_size={batch}", "--set", f"steps={steps}",
        "--steps-budget", "--threads", "1", "--no-progress", "--out", str(work / "run"),
    ]  # fmt: skip
    peak = dict.fromkeys(STATUS_FIELDS, 0)
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    while child.poll() is None:
        total: dict[str, int] = {}
        for p in _tree(child.pid):
            for k, v in _status_kib(p).items():
                total[k] = total.get(k, 0) + v
        for k, v in total.items():
            peak[k] = max(peak[k], v)
        time.sleep(0.2)
    log = child.stdout.read() if child.stdout else ""
    if child.returncode != 0:
        raise SystemExit(f"tdsg train failed ({child.returncode}):\n{log[-3000:]}")
    return {
        "command": " ".join(cmd),
        "wall_s": round(time.perf_counter() - t0, 1),
        "peak_kib": peak,
        "children_maxrss_kib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss,
        "log_tail": log.strip().splitlines()[-3:],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", required=True, help="a state dataset whose rows get the frames")
    ap.add_argument("--frames", type=int, default=1_000_000, help="rows with a frame (at most the dataset's)")
    ap.add_argument("--work", default="/tmp/frame-memory", help="folder for the 12 GB dataset and the run")
    ap.add_argument("--steps", type=int, default=2000, help="GCBC gradient steps")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--encoder", default="small", choices=("small", "impala"))
    ap.add_argument("--seed", type=int, default=0, help="seed of the random pixels")
    ap.add_argument("--keep", action="store_true", help="keep the dataset and the run under --work")
    ap.add_argument("--out", help="write the figures as JSON here")
    a = ap.parse_args()

    states = dataset.load(a.states)
    env = f"visual-{states.metadata.get('env')}"  # the camera env of the states' maze
    if env not in registry.VISUAL_ENV_NAMES:
        raise SystemExit(
            f"{a.states}: env {states.metadata.get('env')!r} has no camera env ({registry.VISUAL_ENV_NAMES})"
        )
    n = min(a.frames, len(states))
    if n < a.frames:
        print(f"{a.states} has {len(states):,} rows: {n:,} frames, not {a.frames:,}")
    work = Path(a.work)
    data, write_s = write_frames(states, work, n, a.seed)
    size = data.stat().st_size
    print(f"wrote {data}: {n:,} frames, {size / 2**30:.2f} GiB in {write_s:.0f} s")
    t0 = time.perf_counter()
    loaded = dataset.load(data)
    load_s = time.perf_counter() - t0
    mapped = isinstance(loaded.images, np.memmap)
    del loaded
    train = train_and_watch(data, env, work, a.steps, a.batch, a.encoder)
    gib = {k: v / 2**20 for k, v in train["peak_kib"].items()}
    result = {
        "frames": n,
        "frame_shape": list(FRAME),
        "dataset_bytes": size,
        "write_s": round(write_s, 1),
        "load_s": round(load_s, 3),
        "images_memory_mapped": mapped,
        "steps": a.steps,
        "batch": a.batch,
        "encoder": a.encoder,
        "train": train,
        "peak_gib": {k: round(v, 3) for k, v in gib.items()},
        # the kernel's maxrss sees the peak between two samples
        "within_16_gib": max(gib["VmRSS"], train["children_maxrss_kib"] / 2**20) <= 16.0,
        "hardware": hardware.hardware(),
    }
    print(
        f"load {load_s:.2f} s (images memory-mapped: {mapped}); {a.steps} GCBC steps in {train['wall_s']} s;"
        f" peak VmRSS {gib['VmRSS']:.2f} GiB = RssAnon {gib['RssAnon']:.2f} + RssFile {gib['RssFile']:.2f}"
        f" (+ shmem {gib['RssShmem']:.2f}); within 16 GiB: {result['within_16_gib']}"
    )
    if not a.keep:
        data.unlink()
    if a.out:
        atomic.write_json(Path(a.out), result)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
