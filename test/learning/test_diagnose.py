"""`tdsg diagnose`: BFS waypoints, the per-method low-level conditioning, Spearman, and a real report."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from tdsg_fixtures import maze_dataset

from tdsg_learning import agents, envs
from tdsg_learning.agents import hiql, tdsg
from tdsg_learning.evaluation import diagnose, rollouts
from tdsg_learning.training import trainer

ENV = "pointmaze-medium"
OPTS = dict(log_every=50, checkpoint_every=100, progress=False, tensorboard=False)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("diagnose")
    data = maze_dataset(ENV, trajectories=10, steps=200, seed=2)
    out = {}
    for method, agent in (("tdsg", tdsg), ("hiql", hiql)):
        cfg = agent.config_for("tiny", ENV, **({"anchor_delta": 3.0} if method == "tdsg" else {}))
        out[method] = trainer.train(
            root / method, agent, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS)
        )
    return out


def test_waypoint_is_k_cells_closer_on_a_shortest_path():
    env = envs.make(ENV)
    maze = env.maze
    rng = np.random.default_rng(0)
    cells = maze.free_cells()
    for k in (1, 2, 3):
        wp = diagnose.Waypoints(maze, k)
        for _ in range(40):
            s, g = (cells[i] for i in rng.choice(len(cells), 2, replace=False))
            obs = np.array([*maze.cell_to_xy(*s), 0.3, -0.1])
            goal = np.array([*maze.cell_to_xy(*g), 0.0, 0.0]) + np.array([0.05, -0.02, 0, 0])
            w = wp(obs, goal)[0]
            d = maze.bfs_distances(g)
            if d[s] <= k:
                np.testing.assert_array_equal(w, goal)  # the real goal, exact xy
            else:
                cell = maze.xy_to_cell(*w[:2])
                assert d[cell] == d[s] - k
                np.testing.assert_allclose(w[:2], maze.cell_to_xy(*cell))
                np.testing.assert_array_equal(w[2:], goal[2:])
    with pytest.raises(ValueError, match="k must be >= 1"):
        diagnose.Waypoints(maze, 0)


def test_spearman_against_hand_computed_values():
    assert diagnose.spearman(np.arange(10.0), np.arange(10.0) ** 3) == pytest.approx(1.0)
    assert diagnose.spearman(np.arange(10.0), -np.arange(10.0)) == pytest.approx(-1.0)
    # Ties get average ranks: x ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4) -> 4.5 / sqrt(4.5 * 5).
    assert diagnose.spearman(np.array([1, 2, 2, 3]), np.array([1, 2, 3, 4])) == pytest.approx(
        4.5 / np.sqrt(4.5 * 5)
    )
    assert np.isnan(diagnose.spearman(np.ones(5), np.arange(5.0)))


class StraightLine:
    """PD toward the goal's xy in a straight line: hits walls toward a far goal, fine toward a near one."""

    method = "straight"
    anchor_observations = None

    def subgoal(self, obs, goal):
        return np.atleast_2d(goal)

    def act(self, obs, cond):
        obs, cond = np.atleast_2d(obs), np.atleast_2d(cond)
        return np.clip(10.0 * (cond[:, :2] - obs[:, :2]) - obs[:, 2:4], -1.0, 1.0)

    def __call__(self, obs, goal):
        return self.act(obs, self.subgoal(obs, goal))


def test_waypoints_turn_a_straight_line_controller_into_a_maze_solver():
    """Real MuJoCo rollouts: the waypoint mode is what separates guidance from control."""
    specs = rollouts.episode_specs(ENV, "random", 8, seed=1)
    far = sum(r.success for r in rollouts.run_episodes(StraightLine(), ENV, specs, max_steps=400))
    guided = diagnose.GuidedPolicy(StraightLine(), ENV, k=1, mode="waypoint")
    near = sum(r.success for r in rollouts.run_episodes(guided, ENV, specs, max_steps=400))
    assert near == len(specs)
    assert far <= len(specs) // 2, "random pairs >= 6 cells apart should mostly need turns"


def test_low_level_conditioning_is_what_each_method_trained_on(runs):
    rng = np.random.default_rng(0)
    s = rng.normal(size=(5, 4)).astype(np.float32)
    w = rng.normal(size=(5, 4)).astype(np.float32)

    p = agents.load_policy(runs["tdsg"])
    cond = diagnose.subgoal_conditioner(p)(s, w)
    with torch.no_grad():
        d = p.psi(torch.from_numpy(w)) - p.psi(torch.from_numpy(s))
        ref = (d / d.norm(dim=-1, keepdim=True)).numpy()
    np.testing.assert_allclose(cond, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(cond, axis=1), 1.0, rtol=1e-5)

    p = agents.load_policy(runs["hiql"])
    cond = diagnose.subgoal_conditioner(p)(s, w)
    value = hiql.build_networks(p.config, 4, 2)["value"]
    from tdsg_learning.training import rundir

    rundir.load_weights(runs["hiql"] / rundir.WEIGHTS, {"value": value})
    with torch.no_grad():
        ref = value.rep(torch.from_numpy(s), torch.from_numpy(w)).numpy()
    np.testing.assert_allclose(cond, ref, rtol=1e-5, atol=1e-6)
    # The guided policy hands exactly that vector to the low level.
    guided = diagnose.GuidedPolicy(p, ENV, k=2, mode="low_level")
    np.testing.assert_allclose(
        guided.subgoal(s, w), diagnose.subgoal_conditioner(p)(s, guided.waypoints(s, w))
    )


def test_cli_report_on_a_real_run(runs, tmp_path):
    out = tmp_path / "diag.json"
    proc = subprocess.run(
        [sys.executable, "-m", "tdsg_ros.cli", "diagnose", str(runs["tdsg"]), "--episodes", "3",
         "--pairs", "300", "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out}" in proc.stdout
    rep = json.loads(out.read_text())
    assert rep["method"] == "tdsg" and rep["episodes"] == 3
    assert set(rep["modes"]) == set(diagnose.MODES)
    for r in rep["modes"].values():
        assert 0.0 <= r["success"] <= 1.0 and r["successes"] == round(3 * r["success"])
    d = rep["distance"]
    assert d["pairs"] > 250 and -1.0 <= d["spearman"] <= 1.0
    assert d["median_bfs_cells"] <= d["max_bfs_cells"]
    assert np.isfinite(d["spearman_near"]) and np.isfinite(d["spearman_far"])


def test_cli_names_a_missing_run(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "tdsg_ros.cli", "diagnose", str(tmp_path / "nope")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "nope/config.json not found" in proc.stderr


def test_cli_table_over_two_methods(runs, tmp_path):
    table = tmp_path / "diagnosis.md"
    proc = subprocess.run(
        [sys.executable, "-m", "tdsg_ros.cli", "diagnose", str(runs["tdsg"]), str(runs["hiql"]),
         "--episodes", "2", "--pairs", "200", "--table", str(table)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = [line for line in table.read_text().splitlines() if line.startswith("| `")]
    assert [r.split(" | ")[1] for r in rows] == ["tdsg", "hiql"]
    for run, row in zip((runs["tdsg"], runs["hiql"]), rows, strict=True):
        rep = json.loads((run / "diagnose-random.json").read_text())
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[4:7] == [f"{100 * rep['modes'][m]['success']:.0f}" for m in diagnose.MODES]
        assert cells[7] == f"{rep['distance']['spearman']:.2f}"
    # The steps each stage ran (stages.json), by stage name: the tiny preset's fixed counts.
    assert "ψ 200, vae 100, policies 200" in rows[0] and "hiql 200" in rows[1]
    assert "command: `tdsg diagnose" in table.read_text()


def test_steps_trained_reads_the_budgeted_steps_of_a_run_and_of_its_snapshots(tmp_path):
    """Under a time budget the configured steps are caps; the diagnosis reports what each stage got."""
    import json

    from tdsg_learning.evaluation.diagnose import steps_trained

    run = tmp_path / "run"
    (run / "snapshots" / "step_32000").mkdir(parents=True)
    stages = {  # stages.json is written with sorted keys: the order comes from metrics.csv
        "anchors": {"kind": "one-shot"},
        "budget": {"clock": "cpu", "minutes": 30.0},
        "policies": {"kind": "gradient", "steps": 15000},
        "psi": {"kind": "gradient", "steps": 20000},
        "vae": {"kind": "gradient", "steps": 7000},
    }
    (run / "stages.json").write_text(json.dumps(stages, sort_keys=True))
    rows = ["stage,step,global_step,name,value,wall_s", "psi,500,500,loss,1,1", "vae,500,20500,loss,1,2"]
    (run / "metrics.csv").write_text("\n".join([*rows, "policies,500,27500,loss,1,3"]) + "\n")
    assert steps_trained(run) == {"psi": 20000, "vae": 7000, "policies": 15000}
    assert list(steps_trained(run)) == ["psi", "vae", "policies"]
    assert steps_trained(run / "snapshots" / "step_32000") == {"psi": 20000, "vae": 7000, "policies": 5000}
    assert steps_trained(tmp_path / "no-such-run") == {}
