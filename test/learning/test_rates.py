"""Calibrated step budgets: rates files, the steps a bench job gets, and work that is machine-independent."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tdsg_fixtures import saved_maze_dataset

from tdsg_learning.agents import tdsg
from tdsg_learning.experiments import config, rates, runner
from tdsg_learning.experiments.config import jobs_of

ENV = "pointmaze-umaze"
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _rates_file(path: Path, methods: dict[str, dict[str, float]], preset: str = "tiny") -> Path:
    body = {m: {s: {"steps_per_cpu_s": r, "trials": [r] * 3} for s, r in st.items()}
            for m, st in methods.items()}  # fmt: skip
    path.write_text(json.dumps({"format": rates.FORMAT, "preset": preset, "methods": body, "machine": {}}))
    return path


@pytest.mark.parametrize(
    "body, msg",
    [
        ("[]", "not a rates file"),
        ('{"format": "tdsg-rates-1", "preset": "cpu", "methods": {}}', "'methods'"),
        ('{"format": "tdsg-rates-1", "preset": "cpu", "methods": {"gcbc": {"actor": {"steps_per_cpu_s": 0}}}}'
         .replace(" ", ""), r"methods.gcbc.actor.steps_per_cpu_s must be a number > 0"),
        ('{"format": "tdsg-rates-1", "methods": {"gcbc": {"actor": {"steps_per_cpu_s": 3}}}}', "'preset'"),
        ("{", "not JSON"),
    ],
)
def test_bad_rates_files_name_the_file_and_field(tmp_path, body, msg):
    p = tmp_path / "rates.json"
    p.write_text(body)
    with pytest.raises(ValueError, match=msg) as e:
        rates.load(p)
    assert str(p) in str(e.value)


def test_budget_steps_split_tdsg_by_its_shares(tmp_path):
    r = rates.load(_rates_file(tmp_path / "r.json", {"tdsg": {"psi": 100.0, "vae": 400.0, "policies": 50.0}}))
    cfg = tdsg.config_for("tiny", ENV)
    steps = rates.budget_steps(r, "tdsg", 10.0, cfg)
    share = tdsg.TIME_SHARES
    measured = (("psi", 100.0), ("vae", 400.0), ("policies", 50.0))
    want = {s: round(600 * share[s] * rate) for s, rate in measured}
    assert steps == want
    assert rates.equivalent_minutes(r, "tdsg", steps) == pytest.approx(10.0, rel=1e-3)
    assert rates.step_overrides("tdsg", steps) == {
        "psi_steps": want["psi"], "vae_steps": want["vae"], "rl_steps": want["policies"]}
    # Without the VAE its share goes to the other stages: the same minutes of work in all.
    no_vae = rates.budget_steps(r, "tdsg", 10.0, tdsg.config_for("tiny", ENV, use_subgoal_vae=False))
    assert set(no_vae) == {"psi", "policies"}
    assert rates.equivalent_minutes(r, "tdsg", no_vae) == pytest.approx(10.0, rel=1e-3)
    with pytest.raises(ValueError, match="no rate for hiql/hiql"):
        rates.budget_steps(r, "hiql", 1.0, None)


def _bench(tmp_path: Path, data_path: Path, rates_path: Path, extra: str = "") -> Path:
    p = tmp_path / "bench.yaml"
    p.write_text(
        f"name: t\npreset: tiny\ncompute: {{minutes: 0.01, rates: {rates_path}}}\n"
        f"results_root: {tmp_path / 'res'}\n"
        f"datasets: [{{name: u, env: {ENV}, path: {data_path}}}]\n"
        f"methods: [{{method: gcbc, seeds: [0]}}]\n{extra}"
        "eval: {evaluations: 1, snapshot_every: 5, suite_episodes: 1, random_pairs: 1, render: false}\n"
    )
    return p


def test_compute_gives_each_job_fixed_steps_and_no_time_budget(tmp_path):
    r = _rates_file(tmp_path / "r.json", {"gcbc": {"actor": 100.0}})
    cfg = config.load_config(_bench(tmp_path, tmp_path / "d.npz", r))
    job = jobs_of(cfg)[0]
    cmd = runner.train_cmd(cfg, job, tmp_path / "run")
    assert "--no-time-budget" in cmd and "--minutes" not in cmd
    assert cmd[cmd.index("--set") + 1] == "steps=60"  # 0.01 min × 60 s × 100 steps/s
    info = rates.job_steps(cfg, job)
    assert info["steps"] == {"actor": 60} and info["equivalent_minutes"] == pytest.approx(0.01)
    (line,) = [x for x in runner.plan(cfg, lambda d: []) if x.startswith(job.job_id)]  # the --dry-run
    assert line.endswith(f"(steps: actor 60; = 0.01 min at {r})")
    with pytest.raises(ValueError, match="not both"):
        config.load_config(_bench(tmp_path, tmp_path / "d.npz", r, extra="minutes: 3\n"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("methods: [gcbc]\ndatasets: []\ncompute: {minutes: 3}\n")
    with pytest.raises(ValueError, match="exactly 'minutes' and 'rates'"):
        config.load_config(bad)
    clash = _bench(tmp_path, tmp_path / "d.npz", r, extra="")
    clash.write_text(clash.read_text().replace("seeds: [0]}", "seeds: [0], overrides: {steps: 7}}"))
    ccfg = config.load_config(clash)
    with pytest.raises(ValueError, match=r"\['steps'\] set by overrides and by compute"):
        runner.train_cmd(ccfg, jobs_of(ccfg)[0], tmp_path / "run")


def _calibrate(tmp_path: Path, methods: str, *extra: str) -> tuple[Path, list[str]]:
    data = saved_maze_dataset(tmp_path / "u.npz", ENV, trajectories=4, steps=60)
    out = tmp_path / "rates.json"
    cmd = [sys.executable, "-m", "tdsg_ros.cli", "bench", "--calibrate", str(out), "--methods", methods,
           "--preset", "tiny", *extra, "--dataset", str(data), "--steps", "5", "--trials", "3"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"rates written to {out}" in res.stdout
    return out, cmd


def test_calibrate_writes_a_rates_file_the_budget_reads(tmp_path):
    out, cmd = _calibrate(tmp_path, "gcbc")
    raw = json.loads(out.read_text())
    assert raw["machine"]["cpu"] and raw["machine"]["threads"] == 1 and raw["protocol"]["trials"] == 3
    m = raw["methods"]["gcbc"]["actor"]
    assert len(m["trials"]) == 3 and rates.load(out).rate("gcbc", "actor") == sorted(m["trials"])[1]  # median
    bad = subprocess.run([*cmd[:6], "--methods", "nope", "--dataset", cmd[-5]], capture_output=True,
                         text=True)  # fmt: skip
    assert bad.returncode == 2 and "--methods: unknown ['nope']" in bad.stderr


def test_calibrate_a_config_variant_records_it_and_checks_its_fields(tmp_path):
    out, cmd = _calibrate(tmp_path, "gcbc", "--set", "actor_layer_norm=false")
    raw = json.loads(out.read_text())
    assert raw["overrides"] == {"actor_layer_norm": False} and raw["methods"]["gcbc"]["actor"]["trials"]
    bad = [*cmd[:cmd.index("--set") + 1], "actor_layer_norm=3", *cmd[cmd.index("--set") + 2:]]
    res = subprocess.run(bad, capture_output=True, text=True, timeout=600)
    assert res.returncode == 2 and "actor_layer_norm" in res.stderr, res.stderr


@pytest.mark.slow
def test_calibrate_measures_every_tdsg_stage(tmp_path):
    out, _ = _calibrate(tmp_path, "tdsg")
    raw = json.loads(out.read_text())
    assert set(raw["methods"]["tdsg"]) == {"psi", "vae", "policies"}
    assert "precompute_h" in raw["one_shot_cpu_s"]["tdsg"]
    steps = rates.budget_steps(rates.load(out), "tdsg", 1.0, tdsg.config_for("tiny", ENV))
    assert set(steps) == {"psi", "vae", "policies"} and min(steps.values()) >= 1


def test_same_budget_same_weights_whatever_the_load(tmp_path):
    """Two runs of one calibrated job, the second beside a CPU burner, do the same steps and end
    with bit-identical weights: the work no longer depends on the machine's load."""
    data = saved_maze_dataset(tmp_path / "u.npz", ENV, trajectories=4, steps=60)
    r = _rates_file(tmp_path / "r.json", {"gcbc": {"actor": 100.0}})
    cfg = config.load_config(_bench(tmp_path, data, r))
    job = jobs_of(cfg)[0]
    burn = [sys.executable, "-c", "while True: pass"]
    weights = []
    for i in range(2):
        burner = subprocess.Popen(burn) if i else None
        try:
            run = tmp_path / f"run{i}"
            res = subprocess.run(runner.train_cmd(cfg, job, run) + ["--no-progress"], capture_output=True,
                                 text=True, timeout=300)  # fmt: skip
            assert res.returncode == 0, res.stderr[-2000:]
        finally:
            if burner:
                burner.kill()
        stages = json.loads((run / "stages.json").read_text())
        assert stages["actor"]["steps"] == 60
        weights.append((run / "weights.safetensors").read_bytes())
    assert weights[0] == weights[1]


def test_step_counts_read_no_clock_and_no_machine(tmp_path, monkeypatch):
    """A compute job's steps and training command come from the config and the rates file alone:
    computed once here, then again with every clock raising and the machine described as another
    one (other CPU model, core count, load), they are the same; so a second machine runs the same work."""
    import os
    import time

    from tdsg_learning.util import hardware

    r = _rates_file(tmp_path / "r.json", {"tdsg": {"psi": 90.0, "vae": 120.0, "policies": 40.0},
                                          "gcbc": {"actor": 100.0}})  # fmt: skip
    p = _bench(tmp_path, tmp_path / "d.npz", r)
    p.write_text(p.read_text().replace("methods: [{method: gcbc, seeds: [0]}]",
                                       "methods: [{method: gcbc, seeds: [0]}, {method: tdsg, seeds: [0]}]"))
    cfg = config.load_config(p)

    def work() -> list[tuple[dict, list[str]]]:
        return [(rates.job_steps(cfg, j), runner.train_cmd(cfg, j, tmp_path / "run")) for j in jobs_of(cfg)]

    here = work()
    want = {"psi": round(0.6 * 0.35 * 90), "vae": round(0.6 * 0.10 * 120), "policies": round(0.6 * 0.55 * 40)}
    assert [s["steps"] for s, _ in here] == [{"actor": 60}, want]

    def no_clock(*_a: object) -> float:
        raise AssertionError("a step budget read a clock")

    for name in ("time", "monotonic", "perf_counter", "process_time"):
        monkeypatch.setattr(time, name, no_clock)
    monkeypatch.setattr(os, "cpu_count", lambda: 192)
    monkeypatch.setattr(os, "getloadavg", lambda: (50.0, 50.0, 50.0))
    monkeypatch.setattr(hardware, "_cpuinfo", lambda: ("Other CPU 9000", {"amx_bf16"}))
    assert work() == here


def test_tdsg_job_with_learner_schedules_is_bit_identical_under_load(tmp_path):
    """One calibrated TDSG job (every stage, the one-shot stages, the lr decay and the late-started
    actor averages on) trained twice, the second time beside a CPU burner: the same steps per stage
    as the budget says, and weights.safetensors byte for byte the same."""
    data = saved_maze_dataset(tmp_path / "u.npz", ENV, trajectories=4, steps=60)
    r = _rates_file(tmp_path / "r.json", {"tdsg": {"psi": 100.0, "vae": 200.0, "policies": 50.0}})
    p = _bench(tmp_path, data, r)
    row = ("{method: tdsg, seeds: [0], overrides: {anchor_delta: 3.0, lr_decay_last: 0.2, actor_ema: 0.9, "
           "actor_ema_start: 0.5}}")  # fmt: skip
    p.write_text(p.read_text().replace("{method: gcbc, seeds: [0]}", row))
    cfg = config.load_config(p)
    job = jobs_of(cfg)[0]
    want = rates.job_steps(cfg, job)["steps"]
    assert want == {"psi": round(0.6 * 0.35 * 100), "vae": round(0.6 * 0.10 * 200),
                    "policies": round(0.6 * 0.55 * 50)}  # fmt: skip
    weights = []
    for i in range(2):
        burner = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if i else None
        try:
            run = tmp_path / f"run{i}"
            res = subprocess.run(runner.train_cmd(cfg, job, run) + ["--no-progress"], capture_output=True,
                                 text=True, timeout=600)  # fmt: skip
            assert res.returncode == 0, res.stderr[-2000:]
        finally:
            if burner:
                burner.kill()
                burner.wait()
        stages = json.loads((run / "stages.json").read_text())
        assert {s: stages[s]["steps"] for s in want} == want
        weights.append((run / "weights.safetensors").read_bytes())
    assert weights[0] == weights[1]
