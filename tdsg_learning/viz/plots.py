"""Plots: learning curves of a run and bar charts of a results table (PNG, written atomically).

Learning curves read the run's `metrics.csv` (one row per logged step; a
`step` column, optionally a `stage` column, then numeric columns) and the
runner's `evals.csv` (success of checkpoint evaluations over training). The
columns are grouped into panels by name: losses, values/advantages, success.
"""

from __future__ import annotations

import csv
import math
import os
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

# Column-name keywords per panel, checked in order; unmatched numeric columns are not drawn.
PANELS: list[tuple[str, tuple[str, ...]]] = [
    ("loss", ("loss",)),
    ("value", ("value", "v_mean", "q_mean", "adv", "v/", "q/")),
    ("success", ("success",)),
]


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    os.replace(tmp, path)


def read_csv_columns(path: Path) -> dict[str, list[str]]:
    """Columns of a CSV file as lists of strings (missing cells are empty strings)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            raise ValueError(f"{path}: empty CSV, no header")
        cols: dict[str, list[str]] = {k: [] for k in reader.fieldnames}
        for row in reader:
            for k in reader.fieldnames:
                cols[k].append(row.get(k) or "")
    return cols


def _floats(values: Sequence[str]) -> np.ndarray:
    out = np.full(len(values), np.nan)
    for i, v in enumerate(values):
        try:
            out[i] = float(v)
        except ValueError:
            pass
    return out


def _panel_of(name: str) -> str | None:
    low = name.lower()
    for panel, keys in PANELS:
        if any(k in low for k in keys):
            return panel
    return None


def metric_series(metrics: Path) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """Panel -> [(label, steps, values)] from a metrics CSV.

    Long format (the trainer's: `stage,step,global_step,name,value,wall_s`)
    or wide format (`step[,stage],<metric>,...`). Labels are `stage/name`.
    """
    cols = read_csv_columns(metrics)
    if "step" not in cols:
        raise ValueError(f"{metrics}: no 'step' column (columns: {sorted(cols)})")
    # Stages follow each other: the long format's global_step puts them on one axis.
    step = _floats(cols["global_step"] if "global_step" in cols else cols["step"])
    stages = np.asarray(cols.get("stage", [""] * len(step)), dtype=object)
    series: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = defaultdict(list)
    if "name" in cols and "value" in cols:
        names = np.asarray(cols["name"], dtype=object)
        value = _floats(cols["value"])
        pairs = dict.fromkeys(zip(stages.tolist(), names.tolist(), strict=True))
        for stage, name in pairs:
            panel = _panel_of(name)
            m = (stages == stage) & (names == name) & ~np.isnan(value)
            if panel is not None and m.any():
                series[panel].append((f"{stage}/{name}" if stage else name, step[m], value[m]))
        return series
    for name, values in cols.items():
        if name in ("step", "stage", "global_step", "time", "wall_s"):
            continue
        panel = _panel_of(name)
        if panel is None:
            continue
        y = _floats(values)
        for stage in dict.fromkeys(stages.tolist()):
            m = (stages == stage) & ~np.isnan(y)
            if m.any():
                series[panel].append((f"{stage}/{name}" if stage else name, step[m], y[m]))
    return series


def learning_curves(run_dir: str | Path, out: str | Path | None = None, title: str | None = None) -> Path:
    """Draw loss / value / success curves of one run into `learning_curves.png` (returns the path)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    metrics = run_dir / "metrics.csv"
    if not metrics.exists():
        raise FileNotFoundError(f"{metrics}: no metrics.csv in the run directory")
    series = metric_series(metrics)
    evals = run_dir / "evals.csv"
    if evals.exists():
        ec = read_csv_columns(evals)
        es, ey = _floats(ec["step"]), _floats(ec["success"])
        for ts in sorted(set(ec.get("tasks", ["suite"] * len(es)))):
            m = np.array([t == ts for t in ec.get("tasks", ["suite"] * len(es))])
            series["success"].append((f"eval success ({ts})", es[m], ey[m]))
    panels = [p for p, _ in PANELS if series.get(p)]
    if not panels:
        raise ValueError(f"{metrics}: no loss/value/success metrics to plot")
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        for label, x, y in series[panel]:
            order = np.argsort(x, kind="stable")
            ax.plot(x[order], y[order], lw=1, marker="o" if panel == "success" else None, ms=3, label=label)
        ax.set_title(panel)
        ax.set_xlabel("step")
        if panel == "loss" and all(np.all(y > 0) for _, _, y in series[panel]):
            ax.set_yscale("log")
        if panel == "success":
            ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=6, ncol=1 + len(series[panel]) // 8)
        ax.grid(alpha=0.3)
    fig.suptitle(title or run_dir.name)
    path = Path(out) if out is not None else run_dir / "learning_curves.png"
    _savefig(fig, path)
    return path


def bar_chart(
    rows: Sequence[dict],
    path: str | Path,
    group_key: str = "dataset",
    bar_key: str = "method",
    value_keys: Sequence[str] = ("suite_mean", "random_mean"),
    err_keys: Sequence[str] = ("suite_std", "random_std"),
    title: str = "",
) -> Path:
    """Grouped bars (one group per `group_key`, one bar per `bar_key`) with std error bars.

    One subplot per value key (e.g. suite and random success). Missing values
    (None/NaN) leave a gap rather than a zero bar.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(dict.fromkeys(str(r[group_key]) for r in rows))
    bars = list(dict.fromkeys(str(r[bar_key]) for r in rows))
    if not groups or not bars:
        raise ValueError("bar_chart: no rows")
    fig, axes = plt.subplots(
        1, len(value_keys), figsize=(max(5.0, 1.2 * len(groups) * max(1, len(bars)) / 2), 4), squeeze=False
    )
    width = 0.8 / len(bars)
    for ax, vk, ek in zip(axes[0], value_keys, err_keys, strict=True):
        for b, bar in enumerate(bars):
            xs, ys, es = [], [], []
            for g, group in enumerate(groups):
                for r in rows:
                    if str(r[group_key]) == group and str(r[bar_key]) == bar:
                        v, e = r.get(vk), r.get(ek)
                        if v is None or (isinstance(v, float) and math.isnan(v)):
                            continue
                        xs.append(g + (b - (len(bars) - 1) / 2) * width)
                        ys.append(100 * float(v))
                        es.append(
                            0.0 if e is None or (isinstance(e, float) and math.isnan(e)) else 100 * float(e)
                        )
            if xs:
                ax.bar(xs, ys, width, yerr=es, capsize=2, label=bar)
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels(groups, rotation=20, ha="right", fontsize=8)
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 105)
        ax.set_title(vk.replace("_mean", ""))
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    path = Path(path)
    _savefig(fig, path)
    return path
