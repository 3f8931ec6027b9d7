"""Where a bench writes (`Paths`) and its `state.json` (sessions, finished jobs), updated under locks."""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path

from tdsg_learning.experiments.config import BenchConfig, Job
from tdsg_learning.util import atomic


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
