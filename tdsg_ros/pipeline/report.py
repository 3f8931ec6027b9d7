"""The demo's report: `report.md` and a self-contained `report.html` built from the stage artifacts.

Every number comes from a file a stage wrote (dataset, stages.json, eval.json,
the closed-loop JSON); nothing here computes results of its own except
counting the dataset's transitions and trajectories.
"""

from __future__ import annotations

import base64
import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.util.atomic import atomic_write_text


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.0f}%"


def _ci(ci: list[float] | None) -> str:
    return "–" if not ci else f"[{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def dataset_summary(path: Path) -> dict[str, Any]:
    from tdsg_learning.data import dataset

    ds = dataset.load(path)
    return {
        "transitions": len(ds),
        "trajectories": int(np.count_nonzero(ds.terminals)),
        "obs_dim": ds.obs_dim,
        "act_dim": ds.act_dim,
        "images": None if ds.images is None else list(ds.images.shape),  # a camera dataset's frames
    }


def _frames_text(data: dict[str, Any]) -> str:
    """', with N uint8 camera frames of HxWx3' for a camera dataset, else ''."""
    shape = data.get("images")
    return "" if not shape else f", with {shape[0]:,} uint8 camera frames of {'x'.join(map(str, shape[1:]))}"


def closed_loop_summary(ros_eval: dict[str, Any]) -> dict[str, Any]:
    """`tdsg ros eval`'s JSON (per-episode rows) in the shape of `tdsg eval`'s summary."""
    episodes = ros_eval["episodes"]
    per_task: dict[str, Any] = {}
    for row in episodes:
        task = per_task.setdefault(
            str(row["task_id"]),
            {"start_cell": row["start_cell"], "goal_cell": row["goal_cell"], "episodes": 0, "successes": 0},
        )
        task["episodes"] += 1
        task["successes"] += int(bool(row["success"]))
    successes = sum(int(bool(r["success"])) for r in episodes)
    return {
        "episodes": len(episodes),
        "successes": successes,
        "success": successes / len(episodes) if episodes else 0.0,
        "ci95": ros_eval.get("overall", {}).get("ci95"),
        "per_task": per_task,
        "steps_per_s": ros_eval.get("steps_per_s"),
    }


def _success_rows(offline: dict | None, closed: dict | None) -> list[str]:
    rows = ["| task | start → goal | offline success (95% CI) | closed loop over DDS |", "|---|---|---|---|"]
    tasks = sorted(
        set((offline or {}).get("per_task", {})) | set((closed or {}).get("per_task", {})), key=int
    )
    for tid in tasks:
        off = (offline or {}).get("per_task", {}).get(tid)
        clo = (closed or {}).get("per_task", {}).get(tid)
        ref = off or clo
        route = f"{tuple(ref['start_cell'])} → {tuple(ref['goal_cell'])}"
        off_txt = "–" if off is None else f"{off['successes']}/{off['episodes']} {_ci(off.get('ci95'))}"
        clo_txt = "–" if clo is None else f"{clo['successes']}/{clo['episodes']}"
        rows.append(f"| {tid} | {route} | {off_txt} | {clo_txt} |")
    off_all = (
        "–"
        if offline is None
        else (
            f"{offline['successes']}/{offline['episodes']} = "
            f"{_pct(offline['success'])} {_ci(offline.get('ci95'))}"
        )
    )
    clo_all = (
        "–" if closed is None else f"{closed['successes']}/{closed['episodes']} = {_pct(closed['success'])}"
    )
    rows.append(f"| **all** | | **{off_all}** | **{clo_all}** |")
    return rows


def header(size_name: str, env: str, config: dict, run_stages: dict) -> list[str]:
    """The title (a map env by its label, the map's path below it) and the machine: this one's CPU,
    and the CPU, torch and numeric path the run trained with (its stages.json record), since
    success figures vary with them (issue 33: 44/50 on a CPU without bf16 units, 48/50 with)."""
    from tdsg_learning.envs.registry import is_map_env, label, parse_name
    from tdsg_learning.util.hardware import describe, hardware

    lines = [f"# tdsg demo ({size_name}): {label(env)}", ""]
    if is_map_env(env):
        lines += [f"On the map `{parse_name(env)[1]}`.", ""]
    return lines + [
        f"Machine: {platform.node()} · CPU: {hardware()['cpu'] or '?'} · {os.cpu_count()} CPU cores"
        f" · {platform.machine()} · training preset `{config.get('preset')}`,"
        f" method `{config.get('method')}`.",
        "",
        f"Numerics (`run/stages.json`): {describe(run_stages.get('numerics'))}.",
        "",
        "Success figures vary with the CPU, the numeric path and the torch version (bf16 matmuls round "
        "every product's inputs to 8 significant bits), so compare reports made with the same ones.",
        "",
    ]


def build(out: Path, stages: dict, size_name: str, env: str) -> Path:
    """Write `out/report.md` and `out/report.html`; returns the markdown path."""
    from tdsg_learning.training import rundir
    from tdsg_learning.viz import plots

    run = out / "run"
    data = dataset_summary(out / "dataset.npz")
    run_stages = json.loads((run / "stages.json").read_text()) if (run / "stages.json").exists() else {}
    config = rundir.read_record(run)
    offline = json.loads((run / "eval.json").read_text())
    closed_path = out / "closed_loop.json"
    closed = closed_loop_summary(json.loads(closed_path.read_text())) if closed_path.exists() else None
    closed_data = dataset_summary(out / "closed_loop.npz") if (out / "closed_loop.npz").exists() else None
    curves = plots.learning_curves(run, out / "learning_curves.png")
    lines = [
        *header(size_name, env, config, run_stages),
        *_dataset_section(out, data),
        *_anchor_section(out, run_stages, offline),
        *_success_section(out, offline, closed, closed_data, curves),
        *_timing_section(stages, run_stages),
    ]
    markdown_text = "\n".join(lines)
    md_path = out / "report.md"
    atomic_write_text(md_path, markdown_text)
    atomic_write_text(out / "report.html", _html(markdown_text, out))
    return md_path


def _dataset_section(out: Path, data: dict[str, Any]) -> list[str]:
    """The collected bag and the dataset converted from it."""
    return [
        "## Dataset",
        "",
        f"Collected as a rosbag2/MCAP bag (`{out / 'bag'}`), converted to `{out / 'dataset.npz'}`:"
        f" **{data['transitions']:,} transitions** in **{data['trajectories']} trajectories**,"
        f" observation dim {data['obs_dim']}, action dim {data['act_dim']}{_frames_text(data)}.",
        "",
        "```",
        (out / "bag_info.txt").read_text().rstrip() if (out / "bag_info.txt").exists() else "(no bag info)",
        "```",
        "",
    ]


def _anchor_section(out: Path, run_stages: dict[str, Any], offline: dict[str, Any]) -> list[str]:
    """The anchors the trainer chose (when it did) and the offline evaluation's anchor figure."""
    anchors = run_stages.get("anchors", {})  # the trainer's one-shot record: count, fraction, delta, ...
    lines = ["## Anchor states", ""]
    if anchors:
        lines += [
            f"**{anchors.get('count', '–')} anchors** = "
            f"{100 * anchors.get('fraction', float('nan')):.3f}% of the "
            f"dataset (paper: < 1%), δ = {anchors.get('delta', '–')}, max member-to-anchor TD distance "
            f"{anchors.get('max_member_distance', float('nan')):.2f}.",
            "",
        ]
    if offline.get("figure"):
        lines += [f"![anchors and one rollout]({os.path.relpath(offline['figure'], out)})", ""]
    return lines


def _success_section(
    out: Path,
    offline: dict[str, Any],
    closed: dict[str, Any] | None,
    closed_data: dict[str, Any] | None,
    curves: Path,
) -> list[str]:
    """Learning curves, offline and closed-loop success, the closed loop's rate and bag, rollouts."""
    lines = [
        "## Learning curves",
        "",
        f"![learning curves]({os.path.relpath(curves, out)})",
        "",
        "## Success",
        "",
        f"Offline: `tdsg eval`, {offline['episodes_per_task']} episode(s) per task, deterministic policy, "
        f"{offline.get('max_steps') or 1000}-step limit. Closed loop: `tdsg ros eval`, the sim bridge "
        "and the planner + controller (one composed agent process) over FastDDS (lockstep), every "
        "episode recorded to MCAP.",
        "",
    ]
    lines += _success_rows(offline, closed)
    lines += [""]
    if closed is not None and closed.get("steps_per_s"):
        lines += [
            f"Closed-loop rate over DDS: {closed['steps_per_s']:.0f} steps/s (lockstep over DDS).",
            "",
        ]
    if closed_data is not None:
        lines += [
            f"The closed-loop bag (`{out / 'closed_loop_bag'}`) converts back into "
            f"`{out / 'closed_loop.npz'}`: {closed_data['transitions']:,} transitions in "
            f"{closed_data['trajectories']} trajectories{_frames_text(closed_data)}.",
            "",
        ]
    lines += _rollout_section(out, offline)
    return lines


def _rollout_section(out: Path, offline: dict[str, Any]) -> list[str]:
    """Each task's rollout GIF, and in the next column the camera frames along the same rollout."""
    videos = offline.get("videos", {})
    if not videos:
        return []
    strips = offline.get("camera_frames", {})
    tasks = sorted(videos, key=int)
    if not strips:
        return ["## Rollouts", "", *(f"Task {t}: ![rollout task {t}]({os.path.relpath(videos[t], out)})"
                                     for t in tasks), ""]  # fmt: skip
    reads = str(offline.get("env", "")).startswith("visual-")
    lines = [
        "## Rollouts",
        "",
        "Beside each GIF: the sim camera's frames along the same rollout (64x64, the follow view looking "
        "down on the body) at the steps named, and last the goal's frame. "
        + ("They are the frames the policy acted on." if reads else
           "This state run does not read them: they show what a camera run would see."),
        "",
        "| task | rollout | camera frames |",
        "|---|---|---|",
    ]  # fmt: skip
    for t in tasks:
        strip = strips.get(t)
        cell = "–"
        if strip:
            rel = os.path.relpath(strip["path"], out)
            cell = f"![camera frames task {t}]({rel})<br>steps {', '.join(map(str, strip['steps']))}, goal"
        lines.append(f"| {t} | ![rollout task {t}]({os.path.relpath(videos[t], out)}) | {cell} |")
    return lines + [""]


def _timing_section(stages: dict[str, Any], run_stages: dict[str, Any]) -> list[str]:
    """Wall-clock time of each demo stage, then of each training stage (from run/stages.json)."""
    lines = [
        "## Stage wall-clock times",
        "",
        "| stage | command | wall (s) | this run |",
        "|---|---|---|---|",
    ]
    for name, rec in stages.items():
        lines.append(
            f"| {name} | `{rec['command']}` | {rec['wall_s']:.1f} | "
            f"{'reused' if rec.get('reused') else 'ran'} |"
        )
    total = sum(rec["wall_s"] for rec in stages.values())
    lines += [f"| **total** | | **{total:.1f}** | |", ""]
    if run_stages:
        lines += [
            "Training stages (`run/stages.json`):",
            "",
            "| stage | wall (s) | steps/s |",
            "|---|---|---|",
        ]
        pipeline_order = ["psi", "precompute_h", "subgoals", "vae", "anchors", "policies"]
        # Stage records have a kind; "numerics" and "budget" describe the whole run (said above).
        named = [n for n, rec in run_stages.items() if isinstance(rec, dict) and "kind" in rec]
        ordered = sorted(named, key=lambda n: pipeline_order.index(n) if n in pipeline_order else 99)
        for name in ordered:
            rec = run_stages[name]
            sps = rec.get("steps_per_s")
            lines.append(
                f"| {name} | {rec.get('wall_s', float('nan')):.1f} | {'' if sps is None else f'{sps:.0f}'} |"
            )
        lines += [""]
    return lines


def _html(markdown_text: str, base: Path) -> str:
    """Markdown → one HTML file with the images inlined, so it opens anywhere."""
    import re

    import markdown

    body = markdown.markdown(markdown_text, extensions=["tables", "fenced_code"])

    def inline(match: re.Match) -> str:
        src = match.group(1)
        path = base / src
        if not path.is_file():
            return match.group(0)
        mime = "image/gif" if path.suffix == ".gif" else "image/png"
        return f'src="data:{mime};base64,{base64.b64encode(path.read_bytes()).decode()}"'

    body = re.sub(r'src="([^"]+)"', inline, body)
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px}"
        "img{max-width:100%}pre{background:#f4f4f4;padding:8px;overflow-x:auto}"
    )
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>tdsg demo</title><style>{style}</style>"
        f"</head><body>{body}</body></html>"
    )
