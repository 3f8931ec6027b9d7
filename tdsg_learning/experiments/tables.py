"""The bench's tables: mean ± std over seeds, table.md/csv/png (pooled episodes and breakdowns: pooled.py)."""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.envs.tasks import TASK_SETS
from tdsg_learning.evaluation.stats import wilson_interval
from tdsg_learning.experiments import protocol
from tdsg_learning.experiments.config import BenchConfig, jobs_of
from tdsg_learning.experiments.pooled import breakdown_lines, pooled_success
from tdsg_learning.experiments.state import Paths
from tdsg_learning.util import atomic
from tdsg_learning.util.hardware import describe, hardware, numerics_lines, run_numerics


def _mean_std(xs: list[float]) -> tuple[float, float]:
    if not xs:
        return (math.nan, math.nan)
    a = np.asarray(xs, dtype=float)
    # Sample std over seeds (ddof=1), 0 for a single seed.
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def suite_swing(result: dict[str, Any], last: int) -> float:
    """How far a run's suite success moves between its last `last` snapshot evaluations (max − min,
    0-1); nan without them. Issue 12's stability target reads this on the medium maze."""
    evals = [e["success"] for e in result.get("evaluations", {}).get("suite", []) if "success" in e][-last:]
    return float(max(evals) - min(evals)) if len(evals) >= 2 else math.nan


def aggregate(cfg: BenchConfig, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dataset, method label): mean ± std over seeds of each seed's last-K mean."""
    rows = []
    for d in cfg.datasets:
        for m in cfg.methods:
            if d.methods and m.label not in d.methods:
                continue
            rs = sorted(
                (r for r in results if r["dataset"] == d.name and r["label"] == m.label),
                key=lambda r: r["seed"],
            )
            su, ss = _mean_std([r["suite"] for r in rs])
            ru, rsd = _mean_std([r["random"] for r in rs])
            fu, fsd = _mean_std([r["far"] for r in rs if "far" in r])
            rows.append(
                {
                    "dataset": d.name,
                    "env": d.env,
                    "method": m.label,
                    "base_method": m.method,
                    "overrides": json.dumps(dict(m.overrides)) if m.overrides else "",
                    "seeds_done": len(rs),
                    "seeds_planned": len([x for x in m.seeds if not d.seeds or x in d.seeds]),
                    "suite_mean": su,
                    "suite_std": ss,
                    "random_mean": ru,
                    "random_std": rsd,
                    "far_mean": fu,
                    "far_std": fsd,
                    "suite_per_seed": " ".join(f"{100 * r['suite']:.0f}" for r in rs),
                    "random_per_seed": " ".join(f"{100 * r['random']:.0f}" for r in rs),
                    "far_per_seed": " ".join(f"{100 * r['far']:.0f}" for r in rs if "far" in r),
                    # The largest over seeds: the target is on every run, not on the average run.
                    "suite_swing": max((suite_swing(r, cfg.eval.table_last) for r in rs), default=math.nan),
                }
            )
    return rows


def _epoch(session: dict[str, Any]) -> float:
    import calendar

    return float(calendar.timegm(time.strptime(session["start"], "%Y-%m-%dT%H:%M:%SZ")))


def job_cpu(sessions: list[dict[str, Any]], result: dict[str, Any]) -> str:
    """The CPU a finished job trained on: that of the latest session started before the job's
    last start ("?" for jobs recorded before they were timestamped). A job resumed in a later
    session on another machine counts as that machine's; its train time is split between them."""
    if "started_at" not in result:
        return "?"
    before = [x for x in sessions if "start" in x and _epoch(x) <= result["started_at"] + 1.0]
    if not before:
        return "?"
    return str(max(before, key=_epoch).get("hardware", {}).get("cpu", "?"))


def wall_clock(sessions: list[dict[str, Any]], results: list[dict[str, Any]]) -> tuple[float, int]:
    """(seconds from the first session's start to the last session end or job finish, the most jobs
    that ran at once). Concurrency counts overlapping job intervals where jobs recorded them, and
    falls back to the sessions' own `parallel` for runs from before jobs were timestamped."""
    timed = [x for x in sessions if "start" in x]
    if not timed:
        return 0.0, 1
    starts = [_epoch(x) for x in timed]
    ends = [t + x.get("wall_s", 0.0) for t, x in zip(starts, timed, strict=True)]
    ends += [r["finished_at"] for r in results if "finished_at" in r]
    events = sorted(
        [(r["started_at"], 1) for r in results if "started_at" in r]
        + [(r["finished_at"], -1) for r in results if "finished_at" in r],
        key=lambda e: (e[0], e[1]),
    )
    most = running = 0
    for _, delta in events:
        running += delta
        most = max(most, running)
    most = max(most, max((x.get("parallel", 1) for x in sessions), default=1))
    return max(ends) - min(starts), most


def _hardware_lines(cpus: dict[str, str]) -> list[str]:
    """Which jobs ran on which CPU, when the finished jobs span more than one: a time budget buys
    a different number of steps on each, so only jobs on one CPU compare at equal compute."""
    kinds = sorted(set(cpus.values()))
    if len(kinds) < 2:
        return []
    lines = [
        "- **jobs ran on different CPUs** (equal CPU-minutes are equal compute only on one CPU; "
        "compare methods within a CPU):"
    ]
    for cpu in kinds:
        jobs = sorted(j for j, c in cpus.items() if c == cpu)
        lines.append(f"  - {cpu}: {len(jobs)} job(s): " + ", ".join(f"`{j}`" for j in jobs))
    return lines


def _wilson(lo: float, hi: float) -> str:
    return "" if math.isnan(lo) else f" [{100 * lo:.0f}–{100 * hi:.0f}]"


def _points(x: float) -> str:
    return "—" if math.isnan(x) else f"{100 * x:.0f}"


def _pct(mean: float, std: float) -> str:
    if math.isnan(mean):
        return "—"
    return f"{100 * mean:.1f} ± {100 * std:.1f}"


def _k(n: int) -> str:
    return f"{n / 1000:.1f}k" if n >= 1000 else str(n)


def work_lines(cfg: BenchConfig, results: list[dict[str, Any]]) -> list[str]:
    """The work each row's runs did: steps of every gradient stage (per seed when they differ) and,
    under calibrated budgets, the minutes of the calibration machine those steps stand for."""
    rows = []
    for d in cfg.datasets:
        for m in cfg.methods:
            rs = sorted((r for r in results if r["dataset"] == d.name and r["label"] == m.label),
                        key=lambda r: r["seed"])  # fmt: skip
            if not rs:
                continue
            per_seed = [" / ".join(f"{k} {_k(v)}" for k, v in (r.get("stage_steps") or {}).items()) or "?"
                        for r in rs]  # fmt: skip
            steps = per_seed[0] if len(set(per_seed)) == 1 else "; ".join(
                f"seed {r['seed']}: {s}" for r, s in zip(rs, per_seed, strict=True))  # fmt: skip
            work = rs[0].get("compute", {}).get("equivalent_minutes")
            rows.append(f"| {d.name} | {m.label} | {steps} | {work if work is not None else '—'} |")
    if not rows:
        return []
    unit = (f"calibrated budget: {cfg.compute.minutes:g} min of work at the rates in `{cfg.compute.rates}`"
            if cfg.compute else "time budget: steps vary with the machine and its load")  # fmt: skip
    return ["", f"Work per job ({unit}):", "", "| dataset | method | gradient steps per stage | "
            "equivalent minutes |", "|---|---|---|---|", *rows]  # fmt: skip


def write_tables(cfg: BenchConfig, paths: Paths, command: str) -> dict[str, Path]:
    """table.md, table.csv, runs.csv and table.png from the finished jobs in state.json."""
    state_p = paths.root / "state.json"
    state = json.loads(state_p.read_text()) if state_p.exists() else {"sessions": [], "jobs": {}}
    wanted = {j.job_id for j in jobs_of(cfg)}
    results = [r for jid, r in state["jobs"].items() if jid in wanted]
    sets = [ts for ts in TASK_SETS if any(ts in r for r in results)] or ["suite", "random"]
    rows = _rows_with_intervals(cfg, paths, results, sets)
    out = {"csv": paths.root / "table.csv", "runs": paths.root / "runs.csv", "md": paths.root / "table.md"}
    _write_csv(out["csv"], rows)
    sessions = state.get("sessions", [])
    cpus, numerics = _write_runs_csv(cfg, paths, out["runs"], results, sets, sessions)
    elapsed, side_by_side = wall_clock(sessions, results)
    lines = [
        *_header_lines(cfg, command, sets, len(wanted), len(results), sessions, side_by_side),
        *_hardware_lines(cpus),
        *numerics_lines(numerics),
        *_wall_clock_lines(elapsed, sessions, results),
        *_success_table(rows, sets),
        *protocol.paired_lines(rows, results, sets),
        *protocol.trend_lines(results),
        *work_lines(cfg, results),
        *breakdown_lines(cfg, paths, results),
        *_failed_lines(state, wanted),
    ]
    atomic.atomic_write_text(out["md"], "\n".join(lines) + "\n")
    done_rows = [r for r in rows if r["seeds_done"]]
    if done_rows:
        from tdsg_learning.viz import plots

        out["png"] = plots.bar_chart(done_rows, paths.root / "table.png", title=cfg.name)
    return out


def _rows_with_intervals(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]], sets: list[str]
) -> list[dict[str, Any]]:
    """aggregate's rows, each with the Wilson interval of its episodes pooled over seeds per task set."""
    rows = aggregate(cfg, results)
    pooled = {ts: pooled_success(cfg, paths, results, ts) for ts in sets}
    for r in rows:
        for ts in sets:
            wins, n = pooled[ts].get((r["dataset"], r["method"]), (0, 0))
            lo, hi = wilson_interval(wins, n) if n else (math.nan, math.nan)
            r[f"{ts}_pooled_episodes"], r[f"{ts}_wilson_lo"], r[f"{ts}_wilson_hi"] = n, lo, hi
    return rows


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """table.csv: the rows as they are, floats to 4 decimals."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()) if rows else ["dataset", "method"])
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic.atomic_write_text(path, buf.getvalue())


def _write_runs_csv(
    cfg: BenchConfig,
    paths: Paths,
    path: Path,
    results: list[dict[str, Any]],
    sets: list[str],
    sessions: list[dict[str, Any]],
) -> tuple[dict[str, str], dict[str, str]]:
    """runs.csv, one row per finished job; returns each job's CPU and numerics for table.md's header."""
    rfields = ["dataset", "method", "label", "seed", *sets, "n_evaluations", "train_s_total", "eval_s_total"]
    cpus = {r["job"]: job_cpu(sessions, r) for r in results}
    job_of = {j.job_id: j for j in jobs_of(cfg)}
    # From the run directories: gone in a checkout of committed results, then "not recorded".
    numerics = {r["job"]: describe(run_numerics(paths.run_dir(job_of[r["job"]]))) for r in results}
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=[*rfields, "cpu", "numerics"], extrasaction="ignore")
    w.writeheader()
    for r in sorted(results, key=lambda r: r["job"]):
        w.writerow({**r, "cpu": cpus[r["job"]], "numerics": numerics[r["job"]]})
    atomic.atomic_write_text(path, buf.getvalue())
    return cpus, numerics


def _header_lines(
    cfg: BenchConfig,
    command: str,
    sets: list[str],
    n_jobs: int,
    n_finished: int,
    sessions: list[dict[str, Any]],
    side_by_side: int,
) -> list[str]:
    """table.md's title, command, config, protocol and hardware bullets."""
    hw = sessions[-1].get("hardware", hardware()) if sessions else hardware()
    ev = cfg.eval
    return [
        f"# {cfg.name}",
        "",
        *([cfg.description, ""] if cfg.description else []),
        f"- command: `{command}`",
        f"- config: `{cfg.source}`; preset `{cfg.preset}`; {n_jobs} jobs, {n_finished} finished",
        f"- protocol: success = mean of each run's last {ev.table_last} of {ev.evaluations} snapshot "
        f"evaluations ({ev.snapshot_every or 'checkpoint_every'} steps apart); "
        f"suite = the env's 5 tasks × {ev.suite_episodes} episodes; random = {ev.random_pairs} held-out "
        f"(start, goal) pairs ≥ 6 BFS cells apart, 1 episode each (seed {ev.seed}); "
        + (
            f"far = {ev.far_pairs} pairs ≥ 15 BFS cells apart (mazes that have them); "
            if "far" in sets
            else ""
        )
        + "table = mean ± std over seeds (%) [Wilson 95% interval of the episodes pooled over seeds "
        "and those evaluations]; suite swing = the largest, over seeds, of max − min of a run's "
        "suite success over those evaluations",
        f"- hardware: {hw.get('cpu', '?')}, {hw.get('cores', '?')} cores, "
        f"bf16 units: {(', '.join(hw['cpu_bf16']) or 'none') if 'cpu_bf16' in hw else '?'}, "
        f"torch {hw.get('torch', '?')}, "
        f"cuda {hw.get('cuda', '?')}; {cfg.threads} thread(s) per job, "
        f"up to {side_by_side} jobs side by side; "
        f"load average at the last session start {hw.get('load_avg', '?')}",
    ]


def _wall_clock_lines(
    elapsed: float, sessions: list[dict[str, Any]], results: list[dict[str, Any]]
) -> list[str]:
    """The wall-clock bullet (elapsed: wall_clock's seconds), after the hardware and numerics bullets."""
    job_s = sum(r.get("train_s_total", 0.0) + r.get("eval_s_total", 0.0) for r in results)
    return [
        f"- wall clock: {elapsed / 3600:.2f} h from the first session's start to the last finish, over "
        f"{len(sessions)} session(s); {job_s / 3600:.2f} h of job time (train + eval, summed over jobs)"
    ]


def _success_table(rows: list[dict[str, Any]], sets: list[str]) -> list[str]:
    """The main table: success per task set, mean ± std [Wilson], per seed, and the suite swing."""
    lines = [
        "",
        "| dataset | method | seeds | "
        + " | ".join(f"{ts} success (%)" for ts in sets)
        + " | "
        + " | ".join(f"{ts} per seed" for ts in sets)
        + " | suite swing (pts) |",
        "|---|---|---|" + "---|" * (2 * len(sets) + 1),
    ]
    for r in rows:
        cells = [
            _pct(r[f"{ts}_mean"], r[f"{ts}_std"]) + _wilson(r[f"{ts}_wilson_lo"], r[f"{ts}_wilson_hi"])
            for ts in sets
        ]
        lines.append(
            f"| {r['dataset']} | {r['method']} | {r['seeds_done']}/{r['seeds_planned']} | "
            + " | ".join(cells)
            + " | "
            + " | ".join(r[f"{ts}_per_seed"] or "—" for ts in sets)
            + f" | {_points(r['suite_swing'])} |"
        )
    return lines


def _failed_lines(state: dict[str, Any], wanted: set[str]) -> list[str]:
    """Jobs of this config that failed and never finished, with the first line of their last error."""
    failed = {k: v for k, v in state.get("failed", {}).items() if k in wanted and k not in state["jobs"]}
    if not failed:
        return []
    return ["", "Failed jobs (last error):", ""] + [
        f"- `{k}`: {v.splitlines()[0] if v else ''}" for k, v in sorted(failed.items())
    ]
