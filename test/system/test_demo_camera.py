"""`tdsg demo --fast --env visual-pointmaze-medium` (issue 32 item 5): the camera variant's stages collect
the state maze with the camera, convert its frames, train TDSG on them and evaluate on the camera env;
without --fast it is refused in one line. (A real run: docs/cameras.md, "The demo report".)"""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_harness import error_line, run_cli

from tdsg_ros.pipeline import demo

ENV = "visual-pointmaze-medium"


def _argv(plan: list[demo.Stage]) -> dict[str, list[str]]:
    return {s.name: s.argv for s in plan}


def _flag(argv: list[str], flag: str) -> str:
    return argv[argv.index(flag) + 1]


def test_camera_demo_stages_record_convert_and_train_on_frames(tmp_path: Path):
    argv = _argv(demo.pipeline(tmp_path, demo.SIZES["fast"], 0, ENV))
    assert "--camera" in argv["collect"] and _flag(argv["collect"], "--env") == "pointmaze-medium"
    for name in ("convert", "closed_loop_convert"):
        assert "--camera" in argv[name] and _flag(argv[name], "--env") == "pointmaze-medium", name
    for name in ("train", "eval"):
        assert _flag(argv[name], "--env") == ENV, name
    assert _flag(argv["closed_loop"], "--env") == ENV
    assert _flag(argv["train"], "--set") == "encoder=small"
    assert "--camera-frames" not in argv["eval"]  # a camera env's eval writes its strips by default


def test_state_demo_asks_eval_for_camera_frames_and_records_no_camera(tmp_path: Path):
    argv = _argv(demo.pipeline(tmp_path, demo.SIZES["fast"], 0, "pointmaze-medium"))
    assert _flag(argv["eval"], "--camera-frames") == str(demo.CAMERA_FRAMES)
    assert not any("--camera" in a for a in argv.values())
    assert "--set" not in argv["train"]


def test_camera_demo_without_fast_is_one_line(tmp_path: Path):
    with pytest.raises(ValueError, match="runs with --fast only"):
        demo.pipeline(tmp_path, demo.SIZES["default"], 0, ENV)
    proc = run_cli("demo", "--env", ENV, "--out", str(tmp_path / "d"), timeout=120)
    error_line(proc, 2, r"visual-pointmaze-medium demo runs with --fast only")
    assert not (tmp_path / "d").exists()
