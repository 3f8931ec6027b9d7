"""The comparison protocol's parts beyond one table row: when snapshots are taken, whether a run had
settled, and whether TDSG's lead over the best baseline holds seed by seed.

- `snapshot_every`: with `eval.snapshot_span` (e.g. 0.2) the evaluated snapshots are spread evenly
  over the last that fraction of the last gradient stage (5 evaluations over the last 20%: at 80, 85,
  90, 95 and 100%). It needs calibrated step budgets (`compute:`), which fix the stage's length.
- `value_trend`: the run's value estimate (the agent's VALUE_METRIC, e.g. TDSG's high_v) over the
  last 10% of its logged steps against the 10% before; a relative change above TREND_FLAG says the
  value was still moving when training stopped, and the table flags the run.
- `paired_lines`: per dataset, the compared method (`subject`, TDSG by default: the bench's question)
  − the best baseline (the other row with the highest mean on the primary task set), per seed they
  share, with a 95% t interval over those seeds.
"""

from __future__ import annotations

import csv
import math
import statistics
from pathlib import Path
from typing import Any

TREND_FLAG = 0.05  # relative change of the value estimate between the last two 10% windows
# Two-sided 95% Student t quantiles by degrees of freedom (1..10); beyond 10, the normal 1.96 is
# within 7% and the intervals are labelled as approximate anyway.
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def snapshot_every(span: float, evaluations: int, last_stage_steps: int) -> int:
    """Steps between snapshots so that `evaluations` of them cover the last `span` of the stage."""
    if not 0 < span <= 1:
        raise ValueError(f"eval.snapshot_span must be in (0, 1], got {span!r}")
    gaps = max(1, evaluations - 1)
    return max(1, round(span * last_stage_steps / gaps))


def value_trend(run_dir: Path, metric: str) -> float | None:
    """(mean of the last 10% − mean of the 10% before) / |mean before| of `metric` in metrics.csv's
    last stage that logs it; None when the run logged fewer than 20 values of it."""
    path = Path(run_dir) / "metrics.csv"
    if not path.exists():
        return None
    by_stage: dict[str, list[float]] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row.get("name") == metric:
                by_stage.setdefault(row["stage"], []).append(float(row["value"]))
    if not by_stage:
        return None
    vals = list(by_stage.values())[-1]
    n = len(vals) // 10
    if n < 2:
        return None
    last, before = statistics.fmean(vals[-n:]), statistics.fmean(vals[-2 * n : -n])
    return (last - before) / max(abs(before), 1e-9)


def paired(tdsg: dict[int, float], base: dict[int, float]) -> tuple[float, float, int] | None:
    """(mean, 95% half-width, seeds) of TDSG − baseline over the seeds both have, in points."""
    seeds = sorted(set(tdsg) & set(base))
    if not seeds:
        return None
    d = [100 * (tdsg[s] - base[s]) for s in seeds]
    if len(d) == 1:
        return d[0], math.nan, 1
    half = T95.get(len(d) - 1, 1.96) * statistics.stdev(d) / math.sqrt(len(d))
    return statistics.fmean(d), half, len(d)


def paired_lines(rows: list[dict[str, Any]], results: list[dict[str, Any]], sets: list[str],
                 primary: str = "random", subject: str = "tdsg") -> list[str]:  # fmt: skip
    """Markdown lines: for each dataset with a `subject` row (the method as configured, not one of its
    ablation rows) and another method's row, the paired differences subject − best other."""
    out = []
    for ds in dict.fromkeys(r["dataset"] for r in rows):
        mine = [r for r in rows if r["dataset"] == ds and r["seeds_done"]]
        ours = [r for r in mine if r["base_method"] == subject and r["method"] == subject]
        others = [r for r in mine if r["base_method"] != subject]
        key = primary if primary in sets else sets[0]
        if not ours or not others:
            continue
        best = max(others, key=lambda r: r[f"{key}_mean"])

        def per_seed(label: str, ts: str, ds: str = ds) -> dict[int, float]:
            mine = [r for r in results if r["dataset"] == ds and r["label"] == label and ts in r]
            return {r["seed"]: r[ts] for r in mine}

        cells = []
        for ts in sets:
            p = paired(per_seed(subject, ts), per_seed(best["method"], ts))
            if p is None:
                cells.append("—")
            else:
                mean, half, n = p
                ci = "" if math.isnan(half) else f" ± {half:.1f}"
                sign = "excludes 0" if not math.isnan(half) and abs(mean) > half else "includes 0"
                note = f"{n} seeds; {sign}" if n > 1 else "1 seed; no interval"
                cells.append(f"{mean:+.1f}{ci} ({note})")
        out.append(f"| {ds} | {best['method']} | " + " | ".join(cells) + " |")
    if not out:
        return []
    head = "| dataset | best baseline (by " + primary + ") | " + " | ".join(sets) + " |"
    return ["", "Paired differences, TDSG − best baseline, per seed (points; mean ± 95% t interval over the "
            "seeds both finished):", "", head, "|---|---|" + "---|" * len(sets), *out]  # fmt: skip


def trend_lines(results: list[dict[str, Any]]) -> list[str]:
    """Markdown lines naming the runs whose value estimate was still moving at the end."""
    moving = [r for r in results if r.get("value_trend") is not None and abs(r["value_trend"]) > TREND_FLAG]
    if not moving:
        return []
    items = [f"`{r['job']}` ({100 * r['value_trend']:+.1f}%)" for r in sorted(moving, key=lambda r: r["job"])]
    rule = f"last 10% of logged steps vs the 10% before, > {100 * TREND_FLAG:.0f}%"
    return ["", f"- **value still trending** ({rule}): " + ", ".join(items)]
