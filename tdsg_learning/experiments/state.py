"""Where a bench writes (`Paths`) and its `state.json` (sessions, finished jobs), updated under locks."""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from tdsg_learning.experiments.config import BenchConfig, Job
from tdsg_learning.util import atomic
from tdsg_learning.util.hardware import hardware


@dataclass
class Paths:
    """Where a bench writes."""

    root: Path  # results/<name>
    runs: Path  # run directories

    def run_dir(self, job: Job) -> Path:
        return self.runs / job.dataset.name / job.method.label / f"seed{job.seed}"

    def eval_dir(self, job: Job) -> Path:
        return self.root / "evals" / job.dataset.name / job.method.label / f"seed{job.seed}"

    def log(self, job: Job | None, what: str) -> Path:
        name = what if job is None else f"{job.job_id.replace('/', '__')}__{what}"
        return self.root / "logs" / f"{name}.log"


def paths_of(cfg: BenchConfig) -> Paths:
    root = Path(cfg.results_root) / cfg.name
    runs = Path(cfg.runs_root) / cfg.name if cfg.runs_root else root / "runs"
    return Paths(root, runs)


_STATE_LOCK = threading.Lock()


def update_state(root: Path, fn) -> dict:
    """Read-modify-write state.json under a thread lock and a file lock (two `tdsg bench` runs of
    one config, e.g. an `--only` retry beside the main run, must not drop each other's jobs)."""
    import fcntl

    with _STATE_LOCK, open(root / ".state.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        p = root / "state.json"
        state = json.loads(p.read_text()) if p.exists() else {"sessions": [], "jobs": {}}
        fn(state)
        atomic.atomic_write_text(p, json.dumps(state, indent=1))
        return state


@dataclass(frozen=True)
class Session:
    """A `tdsg bench` run's entry in state.json's sessions, whose wall clock is updated after every job."""

    id: str
    started: float

    @classmethod
    def open(cls, paths: Paths, n_par: int, backend: str, address: str | None, command: str) -> Session:
        """Append this run's session (machine, parallelism, backend, command) to state.json."""
        started = time.time()
        entry = {
            "id": f"{started:.3f}-{os.getpid()}",
            "start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
            "parallel": n_par,
            "backend": backend if address is None else f"{backend} ({address})",
            "hardware": hardware(),
            "command": command,
        }
        update_state(paths.root, lambda s: s["sessions"].append({**entry, "wall_s": 0.0}))
        return cls(entry["id"], started)

    def close(self, state: dict) -> None:
        """Set this session's wall_s to the time since it opened (a killed run still leaves it)."""
        # This run's own entry: another `tdsg bench` of the same config may have appended since.
        mine = [x for x in state["sessions"] if x.get("id") == self.id]
        for x in mine or state["sessions"][-1:]:
            x["wall_s"] = round(time.time() - self.started, 1)
