"""`tdsg demo --fast` end to end: every artifact of the report exists, parses and decodes; a re-run reuses."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tdsg_learning.data import dataset as dataset_lib
from tdsg_ros.pipeline import demo

pytestmark = pytest.mark.ros


def _run_demo(out: Path) -> tuple[subprocess.CompletedProcess, float]:
    start = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-m", "tdsg_ros.cli", "demo", "--fast", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )
    return result, time.monotonic() - start


def _image_ok(path: Path, min_frames: int = 1) -> None:
    assert path.is_file(), f"{path} missing"
    with Image.open(path) as img:
        img.load()
        w, h = img.size
        assert w >= 100 and h >= 100, f"{path}: {w}x{h}"
        frames = getattr(img, "n_frames", 1)
        assert frames >= min_frames, f"{path}: {frames} frames"
        pixels = np.asarray(img.convert("RGB"))
        assert pixels.std() > 1.0, f"{path} is a blank image"


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "demo-fast"
    result, _ = _run_demo(out)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    assert f"report: {out / 'report.md'}" in result.stdout
    return out


def test_report_numbers_parse_and_match_the_stage_outputs(demo_out: Path):
    text = (demo_out / "report.md").read_text()
    for section in ("## Dataset", "## Anchor states", "## Learning curves", "## Success", "## Rollouts",
                    "## Stage wall-clock times"):
        assert section in text, f"report.md lacks {section}"

    data = dataset_lib.load(demo_out / "dataset.npz")
    size = demo.SIZES["fast"]
    assert len(data.observations) == size.trajectories * size.episode_steps
    m = re.search(r"\*\*([\d,]+) transitions\*\* in \*\*(\d+) trajectories\*\*", text)
    assert m and int(m.group(1).replace(",", "")) == len(data.observations)
    assert int(m.group(2)) == int(data.terminals.sum()) == size.trajectories

    run_stages = json.loads((demo_out / "run" / "stages.json").read_text())
    # Issue 33: the CPU, the numeric path and torch, from the training run's own record.
    import torch

    from tdsg_learning.util import hardware

    assert f"Numerics (`run/stages.json`): {hardware.describe(run_stages['numerics'])}" in text
    assert f"CPU: {run_stages['numerics']['cpu']}" in text and f"torch {torch.__version__}" in text
    m = re.search(r"\*\*(\d+) anchors\*\* = ([\d.]+)% of the dataset", text)
    assert m and int(m.group(1)) == run_stages["anchors"]["count"] >= 1
    assert float(m.group(2)) == pytest.approx(100 * run_stages["anchors"]["fraction"], abs=1e-3)

    offline = json.loads((demo_out / "run" / "eval.json").read_text())
    closed = json.loads((demo_out / "closed_loop.json").read_text())
    rows = re.findall(r"^\| (\d) \| \(\d, \d\) → \(\d, \d\) \| (\d+)/(\d+) \[\d+, \d+\] \| (\d+)/(\d+) \|$",
                      text, flags=re.M)
    assert len(rows) == 5, text
    for tid, off_k, off_n, clo_k, clo_n in rows:
        assert int(off_k) == offline["per_task"][tid]["successes"]
        assert int(off_n) == offline["per_task"][tid]["episodes"] == size.eval_episodes
        episodes = [e for e in closed["episodes"] if str(e["task_id"]) == tid]
        assert int(clo_n) == len(episodes) == size.closed_loop_episodes
        assert int(clo_k) == sum(bool(e["success"]) for e in episodes)

    stages = json.loads((demo_out / "stages.json").read_text())
    assert [s.name for s in demo.pipeline(demo_out, size)] == list(stages)
    for name, rec in stages.items():
        m = re.search(rf"^\| {name} \| `tdsg [^`]+` \| ([\d.]+) \| ran \|$", text, flags=re.M)
        assert m, f"no timing row for {name}"
        assert float(m.group(1)) == pytest.approx(rec["wall_s"], abs=0.06) and rec["wall_s"] > 0


def test_report_images_decode_and_html_inlines_them(demo_out: Path):
    text = (demo_out / "report.md").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert any(p.endswith(".gif") for p in images) and any(p.endswith("figure4.png") for p in images)
    assert "learning_curves.png" in images
    # Issue 32 item 5: beside each task's GIF the sim camera's frames along the same rollout.
    strips = [p for p in images if p.endswith("-camera.png")]
    offline = json.loads((demo_out / "run" / "eval.json").read_text())
    written = [str(Path(v["path"]).relative_to(demo_out)) for v in offline["camera_frames"].values()]
    assert sorted(strips) == sorted(written) and len(strips) == 5
    for rel in images:
        _image_ok(demo_out / rel, min_frames=2 if rel.endswith(".gif") else 1)
    html = (demo_out / "report.html").read_text()
    assert html.count("data:image/gif;base64,") == sum(p.endswith(".gif") for p in images)
    assert html.count("data:image/png;base64,") == sum(p.endswith(".png") for p in images)
    assert "<table>" in html


def test_closed_loop_bag_converts_to_the_episodes_it_recorded(demo_out: Path):
    closed = json.loads((demo_out / "closed_loop.json").read_text())
    data = dataset_lib.load(demo_out / "closed_loop.npz")
    assert int(data.terminals.sum()) == len(closed["episodes"])
    # Every step the bridge took is an observation paired with the command that followed it; the
    # observation after an episode's last step may get a command too before the next reset.
    steps = sum(e["steps"] for e in closed["episodes"])
    assert steps <= len(data.observations) <= steps + len(closed["episodes"])
    bag_meta = (demo_out / "closed_loop_bag" / "metadata.yaml").read_text()
    assert "/tdsg/observation" in bag_meta and "/tdsg/command" in bag_meta


def test_rerun_reuses_every_stage_in_under_a_minute(demo_out: Path):
    result, wall = _run_demo(demo_out)
    assert result.returncode == 0, result.stderr[-4000:]
    stages = json.loads((demo_out / "stages.json").read_text())
    assert all(rec["reused"] for rec in stages.values()), stages
    assert result.stdout.count(": reused (inputs unchanged") == len(stages)
    assert wall < 60, f"re-run took {wall:.1f} s"
    assert "| reused |" in (demo_out / "report.md").read_text()
