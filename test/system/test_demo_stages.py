"""The demo's stage runner: reuse keyed on command + input content, failures named, stale records dropped."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tdsg_ros.pipeline import demo


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> Path:
    bag = tmp_path_factory.mktemp("bags") / "b"
    subprocess.run(
        [sys.executable, "-m", "tdsg_ros.cli", "collect", "--steps", "120", "--episode-steps", "60",
         "--seed", "3", "--out", str(bag), "--no-progress"],
        check=True, capture_output=True, timeout=300,
    )
    return bag


def _info_stage(bag: Path, out: Path) -> demo.Stage:
    return demo.Stage("info", ["bag", "info", str(bag)], inputs=[bag], outputs=[out / "info.txt"],
                      stdout_to=out / "info.txt")


def test_reuse_until_an_input_changes(small_bag: Path, tmp_path: Path):
    logs: list[str] = []
    first = demo.run_stages([_info_stage(small_bag, tmp_path)], tmp_path, logs.append)
    assert first["info"]["reused"] is False and "messages:" in (tmp_path / "info.txt").read_text()
    second = demo.run_stages([_info_stage(small_bag, tmp_path)], tmp_path, logs.append)
    assert second["info"]["reused"] is True and second["info"]["key"] == first["info"]["key"]
    # Same command, different bytes in an input file: the stage runs again.
    meta = small_bag / "metadata.yaml"
    meta.write_text(meta.read_text() + "\n")
    third = demo.run_stages([_info_stage(small_bag, tmp_path)], tmp_path, logs.append)
    assert third["info"]["reused"] is False and third["info"]["key"] != first["info"]["key"]
    # A missing output also forces a re-run.
    (tmp_path / "info.txt").unlink()
    again = demo.run_stages([_info_stage(small_bag, tmp_path)], tmp_path, logs.append)
    assert again["info"]["reused"] is False


def test_failed_stage_is_named_and_not_recorded(small_bag: Path, tmp_path: Path):
    demo.run_stages([_info_stage(small_bag, tmp_path)], tmp_path, lambda _: None)
    argv = ["bag", "convert", str(tmp_path / "no-such-bag"), "--out", str(tmp_path / "x.npz")]
    bad = demo.Stage("convert", argv, outputs=[tmp_path / "x.npz"])
    with pytest.raises(demo.StageError, match="stage 'convert' failed"):
        demo.run_stages([_info_stage(small_bag, tmp_path), bad], tmp_path, lambda _: None)
    records = json.loads((tmp_path / "stages.json").read_text())
    assert list(records) == ["info"] and not (tmp_path / "x.npz").exists()


def test_records_of_stages_no_longer_in_the_pipeline_are_dropped(small_bag: Path, tmp_path: Path):
    (tmp_path / "stages.json").write_text(json.dumps({"old_stage": {"key": "k", "wall_s": 1.0}}))
    records = demo.run_stages([_info_stage(small_bag, tmp_path)], tmp_path, lambda _: None)
    assert list(records) == ["info"]
    assert list(json.loads((tmp_path / "stages.json").read_text())) == ["info"]


def test_missing_input_names_the_stage(tmp_path: Path):
    stage = demo.Stage("convert", ["bag", "convert", "x"], inputs=[tmp_path / "absent"])
    with pytest.raises(FileNotFoundError, match="stage 'convert': input .*absent does not exist"):
        demo.stage_key(stage)


def test_demo_on_a_map_passes_the_map_env_to_every_stage_and_keys_collect_on_the_map(tmp_path: Path):
    office = Path(__file__).resolve().parents[2] / "config" / "maps" / "office.yaml"
    stages = {s.name: s for s in demo.pipeline(tmp_path, demo.SIZES["fast"], 0, f"pointmaze@{office}")}
    env = f"pointmaze@{office.resolve()}"
    for name in ("collect", "convert", "train", "eval", "closed_loop"):
        argv = stages[name].argv
        assert argv[argv.index("--env") + 1] == env, name
    assert {p.name for p in stages["collect"].inputs} == {"office.yaml", "office.pgm"}
    # Editing the map changes the collect stage's key, so a re-run collects again.
    copy = tmp_path / "maps"
    copy.mkdir()
    for f in ("office.yaml", "office.pgm"):
        (copy / f).write_bytes((office.parent / f).read_bytes())
    plan = demo.pipeline(tmp_path, demo.SIZES["fast"], 0, f"pointmaze@{copy}/office.yaml")
    moved = {s.name: s for s in plan}
    before = demo.stage_key(moved["collect"])
    (copy / "office.pgm").write_bytes((copy / "office.pgm").read_bytes()[:-1] + b"\x07")
    assert demo.stage_key(moved["collect"]) != before


def test_ant_demo_collects_with_the_expert_and_keys_collect_on_its_weights(tmp_path: Path):
    expert = tmp_path / "ant"
    expert.mkdir()
    (expert / "config.json").write_text("{}")
    (expert / "weights.safetensors").write_bytes(b"w1")
    plan = demo.pipeline(tmp_path / "o", demo.SIZES["fast"], 0, "antmaze-medium", expert)
    stages = {s.name: s for s in plan}
    argv = stages["collect"].argv
    assert argv[argv.index("--expert") + 1] == str(expert)
    before = demo.stage_key(stages["collect"])
    (expert / "weights.safetensors").write_bytes(b"w2")  # a retrained expert: collect again
    assert demo.stage_key(stages["collect"]) != before
    with pytest.raises(ValueError, match="antmaze-medium demo needs --expert"):
        demo.pipeline(tmp_path / "o", demo.SIZES["fast"], 0, "antmaze-medium")
    with pytest.raises(ValueError, match="--expert drives legged bodies"):
        demo.pipeline(tmp_path / "o", demo.SIZES["fast"], 0, "pointmaze-medium", expert)
    with pytest.raises(ValueError, match="not an expert directory"):
        demo.pipeline(tmp_path / "o", demo.SIZES["fast"], 0, "antmaze-medium", tmp_path / "none")


def test_report_header_names_the_cpu_the_numeric_path_and_a_map_by_its_label():
    """Issue 33: the report says which CPU, numeric path and torch its figures came from, and a map
    env's title is its label, not its path."""
    from types import SimpleNamespace

    from tdsg_learning.util import hardware
    from tdsg_ros.pipeline import report

    numerics = hardware.numerics(SimpleNamespace(fast=True, bf16_matmul=True))
    config = {"preset": "demo", "method": "tdsg"}
    env = "pointmaze@/home/me/maps/office.yaml"
    lines = report.header("fast", env, config, {"numerics": numerics})
    assert lines[0] == "# tdsg demo (fast): pointmaze@office"
    text = "\n".join(lines)
    assert "map `/home/me/maps/office.yaml`" in text
    assert f"CPU: {hardware.hardware()['cpu']}" in text
    assert f"Numerics (`run/stages.json`): {hardware.describe(numerics)}" in text
    assert "vary with the CPU, the numeric path and the torch version" in text
    old = "\n".join(report.header("default", "pointmaze-medium", config, {}))
    assert old.startswith("# tdsg demo (default): pointmaze-medium\n")
    assert "Numerics (`run/stages.json`): not recorded" in old
