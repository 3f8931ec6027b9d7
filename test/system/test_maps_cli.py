"""A user's own map through the product: collect -> convert -> train -> eval on it, and every refusal.

The map is generated here (a PNG map_server map, see test/learning/test_maps.py); the example
maps under config/maps/ are checked by the learning tests and the sim bridge test.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "test" / "learning"))
from test_maps import OFFICE, write_png_map  # noqa: E402

from tdsg_learning.envs import tasks  # noqa: E402
from tdsg_ros.cli import main  # noqa: E402


def _tdsg(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(list(args))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def map_run(tmp_path_factory):
    """collect -> bag convert -> train (tiny) on the generated map, all through `tdsg`."""
    import torch

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("maprun")
    (tmp / "maps").mkdir()
    yaml_path = write_png_map(tmp / "maps")
    bag, data, run = tmp / "bag", tmp / "d.npz", tmp / "run"
    assert main(["collect", "--env", "pointmaze", "--map", str(yaml_path), "--steps", "3000",
                 "--episode-steps", "300", "--seed", "1", "--out", str(bag),
                 "--no-progress"]) == 0  # fmt: skip
    assert main(["bag", "convert", str(bag), "--out", str(data)]) == 0
    assert main(["train", "--dataset", str(data), "--env", "pointmaze", "--map", str(yaml_path),
                 "--preset", "tiny", "--threads", "1", "--out", str(run), "--no-progress",
                 "--set", "anchor_delta=3.0"]) == 0  # fmt: skip
    return yaml_path, bag, data, run


def test_the_run_records_its_map_and_evaluates_on_it(map_run, capsys):
    yaml_path, bag, data, run = map_run
    env = f"pointmaze@{yaml_path.resolve()}"
    sidecar = json.loads((bag / "tdsg.json").read_text())
    assert sidecar["env"] == env and sidecar["map"]["files"].keys() == {"gen.yaml", "gen.png"}
    from tdsg_learning.data import dataset

    assert dataset.load(data).metadata["env"] == env
    config = json.loads((run / "config.json").read_text())
    assert config["env"] == env
    record = json.loads((run / "map" / "map.json").read_text())
    assert record["source"] == str(yaml_path.resolve()) and (run / "map" / "gen.png").is_file()
    # The original map file goes away: the run evaluates on its own copy, the map's 5 derived tasks.
    yaml_path.rename(yaml_path.with_suffix(".moved"))
    try:
        rc, out, err = _tdsg(capsys, "eval", str(run), "--episodes", "1", "--workers", "1", "--no-render",
                             "--no-figure", "--max-steps", "200")  # fmt: skip
    finally:
        yaml_path.with_suffix(".moved").rename(yaml_path)
    assert rc == 0, err
    report = json.loads((run / "eval.json").read_text())
    suite = tasks.suite(f"pointmaze@{run / 'map' / 'gen.yaml'}")
    assert [tuple(t["start_cell"]) for t in report["per_task"].values()] == [t.start_cell for t in suite]
    assert report["episodes"] == 5


def test_another_map_is_refused_naming_both(map_run, capsys, tmp_path):
    yaml_path, _, data, run = map_run
    for args in (
        ["eval", str(run), "--map", str(OFFICE), "--episodes", "1", "--no-render", "--no-figure"],
        ["diagnose", str(run), "--env", "pointmaze", "--map", str(OFFICE), "--episodes", "1"],
        ["eval", str(run), "--env", "pointmaze-medium", "--episodes", "1", "--no-render", "--no-figure"],
    ):
        rc, _, err = _tdsg(capsys, *args)
        assert rc == 2, (args, err)
        line = err.strip()
        assert "\n" not in line and "gen.yaml" in line
        assert "office.yaml" in line or "pointmaze-medium" in line
    # A dataset of one map does not train for another.
    rc, _, err = _tdsg(capsys, "train", "--dataset", str(data), "--env", "pointmaze", "--map", str(OFFICE),
                       "--preset", "tiny", "--out", str(tmp_path / "r2"), "--no-progress")  # fmt: skip
    assert rc == 2 and "was recorded on" in err and "office.yaml" in err
    # Over ROS: `tdsg ros eval` refuses before starting a node.
    other = f"pointmaze@{OFFICE}"
    rc, _, err = _tdsg(capsys, "ros", "eval", "--run", str(run), "--env", other, "--episodes", "1")
    assert rc == 2 and "gen.yaml" in err and "office.yaml" in err  # bad input: exit 2 (issue 13)


@pytest.mark.ros
def test_planner_node_refuses_another_map(map_run):
    _, _, _, run = map_run
    proc = subprocess.run(
        [sys.executable, "-m", "tdsg_ros.nodes.planner", "--ros-args", "-p", f"run:={run}",
         "-p", f"env:=pointmaze@{OFFICE}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "parameter 'env'" in proc.stderr and "gen.yaml" in proc.stderr and "office.yaml" in proc.stderr


@pytest.mark.parametrize(
    ("change", "field"), [({"free_thresh": 1.2}, "free_thresh"), ({"image": "none.pgm"}, "image")]
)
def test_bad_map_is_one_line_and_exit_2(tmp_path, capsys, change, field):
    path = write_png_map(tmp_path, **change)
    for cmd in (
        ["collect", "--env", "pointmaze", "--map", str(path), "--out", str(tmp_path / "b")],
        ["demo", "--fast", "--env", "pointmaze", "--map", str(path), "--out", str(tmp_path / "demo")],
    ):
        rc, _, err = _tdsg(capsys, *cmd)
        assert rc == 2, err
        (line,) = err.strip().splitlines()
        assert str(path) in line and f"field '{field}'" in line


def test_map_env_names_its_figures_videos_and_titles_by_a_short_label(map_run, capsys, monkeypatch, tmp_path):
    """Issue 33: a map env's outputs go straight into RUN/figures and RUN/videos as `pointmaze@gen...`,
    not into directories made from the map's path, and titles carry the label, not the path."""
    from tdsg_learning.envs import registry
    from tdsg_learning.evaluation import evaluate as evaluate_mod

    _, _, _, run = map_run
    titles: list[str] = []
    real = evaluate_mod.figure4

    def spy(*args, **kwargs):
        titles.append(kwargs["title"])
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate_mod, "figure4", spy)
    rc, out, err = _tdsg(capsys, "eval", str(run), "--episodes", "1", "--workers", "1", "--max-steps", "15",
                         "--out", str(tmp_path / "eval.json"))  # fmt: skip
    assert rc == 0, err
    report = json.loads((tmp_path / "eval.json").read_text())
    assert Path(report["figure"]) == run / "figures" / "pointmaze@gen-figure4.png"
    assert Path(report["figure"]).is_file()
    assert sorted(Path(v).relative_to(run).as_posix() for v in report["videos"].values()) == [
        f"videos/pointmaze@gen-task{k}.gif" for k in range(1, 6)
    ]
    assert all(Path(v).is_file() for v in report["videos"].values())
    assert sorted(p.name for p in (run / "figures").iterdir()) == ["pointmaze@gen-figure4.png"]
    (title,) = titles
    assert "pointmaze@gen task 1" in title and "/" not in title
    assert out.splitlines()[-2].startswith("pointmaze@gen suite: success")
    assert report["env"] == f"pointmaze@{run / 'map' / 'gen.yaml'}"  # the record keeps the full name
    # The label is a safe file name for any map path; named mazes keep their names.
    assert registry.label("pointmaze@/a b/my map (2).yaml") == "pointmaze@my_map__2_"
    assert registry.label("antmaze@maps/office.pgm.yaml") == "antmaze@office.pgm"
    assert registry.label("pointmaze-medium") == "pointmaze-medium"
