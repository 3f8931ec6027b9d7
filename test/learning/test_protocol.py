"""The comparison protocol: snapshot spacing, value-trend flags, paired differences against references."""

from __future__ import annotations

import math
import statistics

import pytest

from tdsg_learning.experiments import protocol


def test_snapshots_cover_the_last_fraction_evenly():
    every = protocol.snapshot_every(0.2, 5, 40_000)
    assert every == 2000  # 5 evaluations at 32k, 34k, ..., 40k: the last 20%
    last5 = [40_000 - i * every for i in range(5)][::-1]
    assert last5[0] == 0.8 * 40_000 and last5[-1] == 40_000
    with pytest.raises(ValueError, match="snapshot_span must be in"):
        protocol.snapshot_every(1.5, 5, 100)


def _metrics(path, values, name="high_v"):
    rows = ["stage,step,global_step,name,value,wall_s"]
    rows += [f"policies,{i},{i},{name},{v},0" for i, v in enumerate(values)]
    path.write_text("\n".join(rows) + "\n")


def test_value_trend_flags_a_moving_value(tmp_path):
    _metrics(tmp_path / "metrics.csv", [-30.0] * 80 + [-30.0] * 10 + [-27.0] * 10)
    t = protocol.value_trend(tmp_path, "high_v")
    assert t == pytest.approx((-27.0 - -30.0) / 30.0)  # +10%: still moving
    runs = [{"job": "d/tdsg/seed0", "value_trend": t}, {"job": "x", "value_trend": 0.01}]
    lines = protocol.trend_lines(runs)
    assert "d/tdsg/seed0" in lines[-1] and "`x`" not in lines[-1]
    _metrics(tmp_path / "metrics.csv", [-30.0] * 10)
    assert protocol.value_trend(tmp_path, "high_v") is None  # too few values to tell
    assert protocol.value_trend(tmp_path, "v_mean") is None


def test_paired_differences_match_a_hand_computed_t_interval():
    tdsg = {0: 0.70, 1: 0.60, 2: 0.80}
    base = {0: 0.50, 1: 0.55, 2: 0.52, 3: 0.9}  # seed 3 has no TDSG partner: left out
    mean, half, n = protocol.paired(tdsg, base)
    d = [20.0, 5.0, 28.0]
    assert n == 3 and mean == pytest.approx(statistics.fmean(d))
    assert half == pytest.approx(4.303 * statistics.stdev(d) / math.sqrt(3))
    rows = [
        {"dataset": "D", "method": "tdsg", "base_method": "tdsg", "seeds_done": 3, "random_mean": 0.7},
        {"dataset": "D", "method": "hiql", "base_method": "hiql", "seeds_done": 3, "random_mean": 0.52},
        {"dataset": "D", "method": "gcbc", "base_method": "gcbc", "seeds_done": 3, "random_mean": 0.3},
    ]
    results = [{"dataset": "D", "label": "tdsg", "seed": s, "random": v} for s, v in tdsg.items()]
    results += [{"dataset": "D", "label": "hiql", "seed": s, "random": v} for s, v in base.items()]
    results += [{"dataset": "D", "label": "gcbc", "seed": s, "random": 0.3} for s in range(3)]
    lines = protocol.paired_lines(rows, results, ["random"])
    assert lines[-1] == "| D | hiql | +17.7 ± 29.0 (3 seeds; includes 0) |"  # 3 seeds, wide spread
    results = [r for r in results if r["label"] != "tdsg"]  # now +20, +21, +22 points: excludes 0
    results += [{"dataset": "D", "label": "tdsg", "seed": s, "random": base[s] + 0.2 + 0.01 * s}
                for s in range(3)]  # fmt: skip
    assert "excludes 0" in protocol.paired_lines(rows, results, ["random"])[-1]
