"""benchmarks/antmaze_equal_compute.py rebuilds the committed AntMaze table from its own files when the
runs are gone (runs stay out of git), and its means over seeds and margins equal the evaluation files'
success rates averaged by hand."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs/results/antmaze-equal-compute"
JOBS = {  # label: (run directory of an earlier session, no longer on any machine, snapshot steps)
    "medium-tdsg": ("/nonexistent/runs/s6/med-tdsg-noisy-ego-cap", (125000, 135000, 145000)),
    "medium-tdsg-seed1": ("/nonexistent/runs/s8/med-tdsg-seed1", (125000, 135000, 145000)),
    "medium-hiql": ("/nonexistent/runs/s7/med-hiql-ego", (70362, 78180, 83126)),
    "medium-hiql-seed1": ("/nonexistent/runs/s8/med-hiql-seed1", (70362, 78180, 83126)),
}


def _run(out: Path, jobs: dict[str, tuple[str, tuple[int, ...]]]) -> subprocess.CompletedProcess:
    args = [sys.executable, str(REPO / "benchmarks/antmaze_equal_compute.py"), "--out", str(out),
            "--existing-only"]  # fmt: skip
    for label, (run, steps) in jobs.items():
        args += ["--job", f"{label}={run}@{','.join(map(str, steps))}"]
    return subprocess.run(args, capture_output=True, text=True, cwd=REPO)


def _recorded_run(label: str, step: int) -> str:
    rec = json.loads((RESULTS / f"{label}-s{step}-suite-seed0.json").read_text())
    return str(Path(rec["run"]).parents[1])


def test_recorded_jobs_rebuild_the_table_and_average_seeds(tmp_path):
    out = tmp_path / "table"
    shutil.copytree(RESULTS, out)
    jobs = {label: (_recorded_run(label, steps[0]), steps) for label, (_, steps) in JOBS.items()}
    res = _run(out, jobs)
    assert res.returncode == 0, res.stderr
    assert "is not on this machine; using its recorded snapshots" in res.stdout
    rows = json.loads((out / "table.json").read_text())
    committed = json.loads((RESULTS / "table.json").read_text())
    assert rows == [r for r in committed if r["job"] in JOBS]

    def mean(label: str, tasks: str) -> float:  # from the evaluation files themselves
        files = [RESULTS / f"{label}-s{s}-{tasks}-seed0.json" for s in JOBS[label][1]]
        return float(np.mean([json.loads(f.read_text())["success"] for f in files]))

    table = (out / "table.md").read_text()
    for method in ("tdsg", "hiql"):
        both = [mean(f"medium-{method}", "suite"), mean(f"medium-{method}-seed1", "suite")]
        head = f"| antmaze-medium | medium-{method} | {method} | 2 |"
        line = next(ln for ln in table.splitlines() if ln.startswith(head))
        assert f"| {100 * np.mean(both):.1f} | {100 * both[0]:.1f} / {100 * both[1]:.1f} |" in line
    margin = next(ln for ln in table.splitlines() if ln.startswith("| antmaze-medium | +"))
    for seed, suffix in ((0, ""), (1, "-seed1")):
        diff = mean(f"medium-tdsg{suffix}", "suite") - mean(f"medium-hiql{suffix}", "suite")
        assert f"seed {seed}: {100 * diff:+.1f}" in margin


def test_a_gone_run_needs_its_record_and_the_same_run(tmp_path):
    """Without a record the job is refused; a record of another run is not borrowed."""
    out = tmp_path / "table"
    out.mkdir()
    res = _run(out, {"medium-tdsg": JOBS["medium-tdsg"]})
    assert res.returncode != 0 and "no record of step 125000" in res.stderr
    shutil.copytree(RESULTS, out, dirs_exist_ok=True)
    res = _run(out, {"medium-tdsg": ("/nonexistent/other-run", (125000,))})
    assert res.returncode != 0 and "evaluated" in res.stderr and "not /nonexistent/other-run" in res.stderr
