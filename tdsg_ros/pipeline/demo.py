"""`tdsg demo`: the whole product end to end, as a user would run it, with stage reuse.

Each stage is one `tdsg` subcommand run as a subprocess (exactly the command a
user would type, printed before it runs). A stage is skipped when its key — a
hash of its command line and of the content of its input files — matches the
key recorded when it last finished and its outputs still exist, so a re-run
after a finished demo only rebuilds the report. `stages.json` in the output
directory records keys and wall-clock times (written atomically).
"""

from __future__ import annotations

import hashlib
import json
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from tdsg_learning.util.atomic import atomic_write_text, write_json
from tdsg_learning.util.process import python_module

ENV = "pointmaze-medium"
CAMERA_FRAMES = 6  # camera frames beside each rollout GIF in the report (`tdsg eval --camera-frames`)


@dataclass(frozen=True)
class DemoSize:
    """How much data and training one demo variant uses."""

    trajectories: int  # navigate trajectories collected (OGBench shape: 1001 steps each)
    episode_steps: int  # steps per collected trajectory
    preset: str  # training preset of `tdsg train`
    eval_episodes: int  # offline evaluation episodes per task (5 tasks)
    closed_loop_episodes: int  # episodes per task driven through the ROS nodes
    train_threads: int  # torch CPU threads for training


SIZES: dict[str, DemoSize] = {
    # ≤ 25 min on 2 cores: 500 trajectories (~500k transitions) and the `demo` training preset. One torch
    # thread: on 2 cores that share the sim, the nodes and the evaluator, a second thread slowed the
    # 2×256 updates (oversubscribed spinning) far more than it helped.
    "default": DemoSize(
        trajectories=500,
        episode_steps=1001,
        preset="demo",
        eval_episodes=10,
        closed_loop_episodes=1,
        train_threads=1,
    ),
    # ≤ 3 min smoke test: a small bag and the `tiny` preset; the numbers mean nothing, the plumbing is real.
    "fast": DemoSize(
        trajectories=10,
        episode_steps=501,
        preset="tiny",
        eval_episodes=1,
        closed_loop_episodes=1,
        train_threads=1,
    ),
}


@dataclass
class Stage:
    """One step of the pipeline: a `tdsg` command line with the files it reads and writes."""

    name: str
    argv: list[str]  # arguments after `tdsg`
    inputs: list[Path] = field(default_factory=list)  # files/dirs whose content keys the stage
    outputs: list[Path] = field(default_factory=list)  # must all exist for the stage to count as done
    stdout_to: Path | None = None  # also save the command's stdout here (e.g. `bag info`)
    clean: list[Path] = field(default_factory=list)  # stale outputs removed before the stage re-runs


def _hash_path(digest: hashlib._Hash, path: Path) -> None:
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        digest.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        with open(f, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)


def stage_key(stage: Stage) -> str:
    """Hash of the command and the content of its inputs: equal keys mean equal results."""
    digest = hashlib.sha256(json.dumps(stage.argv).encode())
    for path in stage.inputs:
        if not path.exists():
            raise FileNotFoundError(f"stage '{stage.name}': input {path} does not exist")
        _hash_path(digest, path)
    return digest.hexdigest()


class StageError(RuntimeError):
    """A stage's command failed or did not write its outputs."""


def run_stages(stages: Iterable[Stage], out: Path, log: Callable[[str], None] = print) -> dict:
    """Run (or reuse) each stage in order; returns the stage records written to `out/stages.json`."""
    record_path = out / "stages.json"
    stages = list(stages)
    known: dict = json.loads(record_path.read_text()) if record_path.exists() else {}
    # Only this pipeline's stages, in its order (a record of a stage no longer run would mislead).
    records: dict = {s.name: known[s.name] for s in stages if s.name in known}
    for stage in stages:
        key = stage_key(stage)
        previous = records.get(stage.name)
        if previous and previous.get("key") == key and all(p.exists() for p in stage.outputs):
            previous["reused"] = True
            log(
                f"[demo] {stage.name}: reused (inputs unchanged; it took {previous['wall_s']:.1f} s)"
            )
            continue
        for path in stage.clean:
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
        command = [*python_module("tdsg_ros.cli"), *stage.argv]
        log(f"[demo] {stage.name}: tdsg {shlex.join(stage.argv)}")
        start = time.monotonic()
        if stage.stdout_to is not None:
            result = subprocess.run(command, stdout=subprocess.PIPE, text=True)
            sys.stdout.write(result.stdout)
            atomic_write_text(stage.stdout_to, result.stdout)
        else:
            result = subprocess.run(command)
        wall = time.monotonic() - start
        if result.returncode != 0:
            raise StageError(
                f"stage '{stage.name}' failed (exit {result.returncode}): tdsg {shlex.join(stage.argv)}"
            )
        missing = [str(p) for p in stage.outputs if not p.exists()]
        if missing:
            raise StageError(f"stage '{stage.name}' finished but did not write {', '.join(missing)}")
        records[stage.name] = {
            "key": key,
            "wall_s": wall,
            "command": "tdsg " + shlex.join(stage.argv),
            "reused": False,
        }
        write_json(record_path, records, sort_keys=False)
    write_json(record_path, records, sort_keys=False)
    return records


def pipeline(
    out: Path, size: DemoSize, seed: int = 0, env: str = ENV, expert: str | Path | None = None
) -> list[Stage]:
    """The demo's stages: collect → bag info → convert → train → eval → closed loop over DDS → convert.

    `env` may be a map env (`pointmaze@maps/office.yaml`): its files are inputs of the collect stage.
    A legged env (antmaze-*) needs `expert`, the locomotion expert that walks the ant during
    collection (`tdsg expert train`); its weights are an input of the collect stage.
    A camera env (visual-*) collects its state maze with the camera, converts the frames and trains
    TDSG on them (`encoder=small`); the `tiny` size only, since on frames the demo preset would train
    for hours on CPUs. Every variant's report shows camera frames beside the rollout GIFs."""
    from tdsg_learning.envs import maps, registry

    env = registry.canonical(env)
    visual = registry.is_visual(env)
    if visual and size.preset != "tiny":
        raise ValueError(
            f"the {env} demo runs with --fast only: TDSG's `{size.preset}` preset on camera frames "
            "trains for hours on CPUs (docs/cameras.md)"
        )
    collected = registry.state_name(env)  # the maze the bag records (a camera env's frames beside it)
    camera = ["--camera"] if visual else []
    map_files = list(maps.load(registry.parse_name(env)[1]).files) if registry.is_map_env(env) else []
    legged = registry.parse_name(env)[0] != "point"
    if legged and not expert:
        raise ValueError(f"the {env} demo needs --expert DIR (a locomotion expert: tdsg expert train)")
    if expert and not legged:
        raise ValueError(f"--expert drives legged bodies; {env} is the point mass")
    expert_files = [Path(expert) / "config.json", Path(expert) / "weights.safetensors"] if expert else []
    for f in expert_files:
        if not f.is_file():
            raise ValueError(f"--expert {expert}: not an expert directory ({f.name} missing)")
    expert_args = ["--expert", str(expert)] if expert else []
    bag, dataset, run = out / "bag", out / "dataset.npz", out / "run"
    closed_json, closed_bag = out / "closed_loop.json", out / "closed_loop_bag"
    closed_npz = out / "closed_loop.npz"
    weights = [run / "config.json", run / "weights.safetensors"]
    steps = size.trajectories * size.episode_steps
    threads = ["--threads", str(size.train_threads)]
    seed_arg = ["--seed", str(seed)]
    encoder = ["--set", "encoder=small"] if visual else []
    # A state run's strip is rendered by the sim camera for the report alone (a camera env's by default).
    strip = [] if visual else ["--camera-frames", str(CAMERA_FRAMES)]
    return [
        Stage("collect",
              ["collect", "--env", collected, "--kind", "navigate", "--steps", str(steps),
               "--episode-steps", str(size.episode_steps), *seed_arg, *expert_args, *camera,
               "--out", str(bag)],
              inputs=map_files + expert_files, outputs=[bag / "metadata.yaml"], clean=[bag]),
        Stage("bag_info", ["bag", "info", str(bag)], inputs=[bag], outputs=[out / "bag_info.txt"],
              stdout_to=out / "bag_info.txt"),
        Stage("convert", ["bag", "convert", str(bag), *camera, "--env", collected, "--out", str(dataset)],
              inputs=[bag], outputs=[dataset]),
        Stage("train",
              ["train", "--dataset", str(dataset), "--env", env, "--preset", size.preset, *encoder,
               *seed_arg, *threads, "--out", str(run)],
              inputs=[dataset], outputs=weights, clean=[run]),
        Stage("eval", ["eval", str(run), "--env", env, "--episodes", str(size.eval_episodes), *seed_arg,
                       *strip],
              inputs=weights, outputs=[run / "eval.json"]),
        Stage("closed_loop",
              ["ros", "eval", "--run", str(run), "--env", env, "--episodes", str(size.closed_loop_episodes),
               *seed_arg, "--record", str(closed_bag), "--out", str(closed_json)],
              inputs=weights, outputs=[closed_json, closed_bag / "metadata.yaml"],
              clean=[closed_json, closed_bag]),
        # Lockstep: a command answers its observation whenever the busy machine gets to it, so the
        # real-robot staleness limit (0.1 s) would drop rows that are in fact paired correctly.
        Stage("closed_loop_convert",
              ["bag", "convert", str(closed_bag), *camera, "--env", collected, "--staleness", "5",
               "--out", str(closed_npz)],
              inputs=[closed_bag], outputs=[closed_npz]),
    ]  # fmt: skip
