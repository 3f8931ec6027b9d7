"""Issue 31, reliability second round: one case per item, each the item's reproduction on real files
and real CLI subprocesses, then the expected one line / exit code / unchanged data.

Items: run-directory lock, self-contained map copies (absolute and relative image paths),
bag convert --env against the bag's env, far/min-bfs on small maps, the suite of large maps,
strict bench configs.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from cli_harness import REPO, error_line, run_cli

ENV = "pointmaze-umaze"


@dataclass
class World:
    root: Path
    data: Path  # a small umaze dataset
    bag: Path  # a small `tdsg collect` bag of pointmaze-medium


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    from tdsg_fixtures import saved_maze_dataset

    from tdsg_ros.bag.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("reliability2")
    data = saved_maze_dataset(root / "data.npz", ENV, trajectories=4, steps=100)
    collect(CollectConfig(env="pointmaze-medium", steps=200, episode_steps=100, seed=1), root / "bag")
    return World(root, data, root / "bag")


def _train(data: Path, out: Path, *extra: str, env: str = ENV) -> list[str]:
    """A `tdsg train` of GCBC for a few steps (seconds): the plumbing, not the policy."""
    return ["train", "--dataset", str(data), "--env", env, "--preset", "tiny", "--method", "gcbc",
            "--set", "steps=20", "--steps-budget", "--out", str(out), "--no-progress", "--threads", "1",
            *extra]  # fmt: skip


HOLDER = """
import sys, time
from pathlib import Path
from tdsg_learning.training import runlock
run = Path(sys.argv[1])
with runlock.hold(run):
    # What a first `tdsg train` has written before its first checkpoint.
    (run / "config.json").write_text('{"method": "gcbc", "writer": "first"}')
    (run / "metrics.csv").write_text("stage,step,global_step,name,value,wall_s\\n")
    print("held", flush=True)
    sys.stdin.read()  # until the test closes stdin (or kills this process)
"""


def _holder(run: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(run)], cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def case_run_lock(w: World, tmp: Path) -> None:
    """Item 1: a second writer into a run being written is refused, naming the holder's PID; the
    holder's files stay; once the holder is SIGKILLed its stale lock does not block."""
    run = tmp / "run"
    holder = _holder(run)
    try:
        before = {p.name: p.read_bytes() for p in run.iterdir()}
        for extra in ((), ("--resume",)):
            line = error_line(run_cli(*_train(w.data, run, *extra)), 2, rf"PID {holder.pid}\b")
            assert str(run) in line and "another training process" in line, line
        assert {p.name: p.read_bytes() for p in run.iterdir()} == before  # nothing deleted or rewritten
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    proc = run_cli(*_train(w.data, run))  # the killed holder's lock is stale: training proceeds
    assert proc.returncode == 0, proc.stderr
    assert (run / "weights.safetensors").is_file()


MAZE = ["######", "#....#", "#.##.#", "#....#", "######"]
OTHER = ["######", "#....#", "#....#", "#....#", "######"]


def _map_with_image(tmp: Path, image_form: str) -> tuple[Path, Path]:
    """A map_server YAML in tmp/maps whose `image:` has the given form; (yaml, image)."""
    from PIL import Image

    yaml_path = tmp / "maps" / "room.yaml"
    image = {"absolute": tmp / "elsewhere" / "room.png", "subdir": tmp / "maps" / "img" / "room.png",
             "parent": tmp / "room.png"}[image_form]  # fmt: skip
    named = {"absolute": str(image), "subdir": "img/room.png", "parent": "../room.png"}[image_form]
    for d in (yaml_path.parent, image.parent):
        d.mkdir(parents=True, exist_ok=True)
    _draw(image, MAZE)
    yaml_path.write_text(f"image: {named}\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\n"
                         "occupied_thresh: 0.65\nfree_thresh: 0.25\nnegate: 0\n")  # fmt: skip
    assert Image.open(image).size == (60, 50)
    return yaml_path, image


def _draw(image: Path, layout: list[str]) -> None:
    import numpy as np
    from PIL import Image

    occ = np.kron(np.array([[c == "#" for c in row] for row in layout]), np.ones((10, 10), dtype=bool))
    Image.fromarray(np.where(occ, 0, 255).astype(np.uint8)).save(image)  # black occupied, white free


def _map_copy_case(image_form: str) -> Callable[[World, Path], None]:
    def case(w: World, tmp: Path) -> None:
        """Items 2/3: a run's map copy names its own image, so after the original image changes (or
        the originals are gone) the run still loads the maze it was trained on, checked by hash."""
        import yaml

        from tdsg_learning.envs import map_runs, maps, tasks

        yaml_path, image = _map_with_image(tmp, image_form)
        env = f"pointmaze@{yaml_path}"
        suite = tasks.suite(env)
        copy = map_runs.record_in_run(tmp / "run", env)
        assert copy is not None and yaml.safe_load(copy.read_text())["image"] == "room.png"
        assert (copy.parent / "room.png").read_bytes() == image.read_bytes()
        _draw(image, OTHER)  # the original changes after training ...
        if image_form != "absolute":
            yaml_path.unlink()  # ... or is gone altogether
        resolved = map_runs.env_for_run(tmp / "run", env)
        assert resolved == f"pointmaze@{copy}"
        assert maps.load(copy).sha256 == map_runs.run_record(tmp / "run")["layout_sha256"]
        assert tasks.suite(resolved) == suite

    return case


def case_map_old_copy_refused(w: World, tmp: Path) -> None:
    """Item 2, runs copied before the fix: the copy's YAML still names the original (absolute) image;
    once that image changed, loading the run's map is refused naming the copy, not silently used."""
    from tdsg_learning.envs import map_runs

    yaml_path, image = _map_with_image(tmp, "absolute")
    env = f"pointmaze@{yaml_path}"
    map_runs.record_in_run(tmp / "run", env)
    copy = tmp / "run" / "map" / "room.yaml"
    record = map_runs.run_record(tmp / "run")
    copy.write_text(yaml_path.read_text())  # what the old copy was: the YAML byte for byte
    record["files"]["room.yaml"] = map_runs._sha256(copy)
    (copy.parent / "map.json").write_text(json.dumps(record))
    map_runs.env_for_run(tmp / "run", env)  # the original unchanged: still the trained maze
    _draw(image, OTHER)
    with pytest.raises(ValueError, match=r"room.yaml: loads a different maze than the run was trained on"):
        map_runs.env_for_run(tmp / "run", env)


def case_convert_env(w: World, tmp: Path) -> None:
    """Item 4: `bag convert --env X` on a bag that records another env is refused (nothing written);
    --force-env overrides; the bag's own env is accepted."""
    from tdsg_learning.data import dataset

    out = tmp / "d.npz"
    argv = ["bag", "convert", str(w.bag), "--out", str(out), "--no-progress", "--env", "pointmaze-large"]
    line = error_line(run_cli(*argv), 2, r"--env pointmaze-large contradicts the env the bag records "
                      r"\(pointmaze-medium, in tdsg.json\).*--force-env")  # fmt: skip
    assert str(w.bag) in line and not out.exists()
    assert run_cli(*argv, "--force-env").returncode == 0
    assert dataset.load(out).metadata["env"] == "pointmaze-large"
    argv[-1] = "pointmaze-medium"
    assert run_cli(*argv).returncode == 0


SMALL = ["#######", "#.....#", "#.###.#", "#.....#", "#######"]  # longest shortest path: 6 cells
CORRIDOR = ["#" * 22, "#" + "." * 20 + "#", "#" * 22]  # one corridor: pairs up to 19 cells apart


def _grid(tmp: Path, name: str, layout: list[str]) -> Path:
    path = tmp / name
    path.write_text("\n".join(layout) + "\n")
    return path


def case_map_far_refused(w: World, tmp: Path) -> None:
    """Item 5: on a map no pair of which is 15 (or N) cells apart, `--tasks far` / `--min-bfs N` are
    refused with one line (they used to be lowered to the half-diameter while the JSON said 15)."""
    small = _grid(tmp, "small.txt", SMALL)
    base = ["eval", str(tmp / "o"), "--oracle", "--env", "pointmaze", "--map", str(small), "--episodes", "2",
            "--no-render", "--no-figure", "--out", str(tmp / "e.json")]  # fmt: skip
    for extra, n in ((["--tasks", "far"], 15), (["--tasks", "random", "--min-bfs", "7"], 7)):
        error_line(run_cli(*base, *extra), 2, rf"small.txt: no free-cell pair is {n} or more cell steps "
                   r"apart \(its longest shortest path is 6 cells\)")  # fmt: skip
        assert not (tmp / "e.json").exists()


def case_map_far_kept(w: World, tmp: Path) -> None:
    """Item 5: where the map has such pairs, far pairs are 15+ cells apart (not 10 = diameter // 2);
    the default random set still adapts to a small map."""
    from tdsg_learning.envs import registry, tasks
    from tdsg_learning.evaluation.rollouts import episode_specs

    env = f"pointmaze@{_grid(tmp, 'corridor.txt', CORRIDOR)}"
    maze = registry.maze_geometry(env)
    far = episode_specs(env, "far", 30, seed=1)
    assert min(int(maze.bfs_distances(s.goal_cell)[s.start_cell]) for s in far) >= 15
    assert tasks.task_sets_of(env) == ["suite", "random", "far"]
    small = f"pointmaze@{_grid(tmp, 'small.txt', SMALL)}"
    assert tasks.task_sets_of(small) == ["suite", "random"]
    pairs = episode_specs(small, "random", 20)  # default 6 -> min(6, 6 // 2) = 3 on this map
    small_maze = registry.maze_geometry(small)
    assert min(int(small_maze.bfs_distances(p.goal_cell)[p.start_cell]) for p in pairs) >= 3


def case_large_map_suite(w: World, tmp: Path) -> None:
    """Item 6: a 64x64 map's suite derives in well under a second (it took minutes), and a text grid
    beyond 64 cells per side is refused at load like an image one (a 300x300 grid hung tdsg eval)."""
    import time

    sys.path.insert(0, str(REPO / "benchmarks"))
    from map_suite import hall

    from tdsg_learning.envs import tasks

    env = f"pointmaze@{_grid(tmp, 'hall.txt', hall(64))}"
    t0 = time.perf_counter()
    suite = tasks.suite(env)
    took = time.perf_counter() - t0
    assert len(suite) == 5 and took < 5.0, took  # 0.3 s measured; slack for a loaded 2-core box
    big = _grid(tmp, "big.txt", hall(65))
    argv = ["eval", str(tmp / "o"), "--oracle", "--env", "pointmaze", "--map", str(big), "--episodes", "1",
            "--no-render", "--no-figure", "--out", str(tmp / "e.json")]  # fmt: skip
    error_line(run_cli(*argv), 2, r"big.txt: the grid is 65x65 cells, at most 64 per side")


BENCH = {
    "name": "strict", "preset": "tiny",
    "datasets": [{"name": "d1", "env": ENV, "path": "d1.npz"}],
    "methods": [{"method": "gcbc", "seeds": [0, 1]}],
}  # fmt: skip
# Each: (edit of BENCH, pattern of the one line). Every line names the YAML file too.
BENCH_EDITS: dict[str, tuple[Callable[[dict], None], str]] = {
    "top-level-typo": (lambda c: c.update(seed=3), r"unknown field \['seed'\]"),
    "dataset-typo": (lambda c: c["datasets"][0].update(colect="--steps 10"),
                     r"datasets\[0\]: unknown field \['colect'\]"),
    "method-typo": (lambda c: c["methods"][0].update(overides={"lr": 0.1}),
                    r"methods\[0\]: unknown field \['overides'\]"),
    "duplicate-dataset": (lambda c: c["datasets"].append(dict(c["datasets"][0])),
                          r"datasets: duplicate dataset names \['d1'\]"),
    "duplicate-seeds": (lambda c: c["methods"][0].update(seeds=[0, 0]),
                        r"methods\[0\].seeds: duplicate seeds \[0\]"),
    "name-escapes": (lambda c: c.update(name="../../x"), r"name '../../x' must be one plain name"),
    "dataset-name-escapes": (lambda c: c["datasets"][0].update(name="../d"), r"datasets\[0\]: name '../d'"),
}  # fmt: skip


def case_bench_strict(w: World, tmp: Path) -> None:
    """Item 7: typos, duplicate dataset names / seeds and names leaving the results root are refused
    by `tdsg bench --dry-run` with one line naming the file and field; nothing is written. The
    config's `compute:` key stays a known one."""
    import copy

    import yaml

    results = tmp / "results"
    for case, (edit, pattern) in BENCH_EDITS.items():
        raw = copy.deepcopy(BENCH)
        edit(raw)
        cfg = tmp / f"{case}.yaml"
        cfg.write_text(yaml.safe_dump(raw))
        line = error_line(run_cli("bench", str(cfg), "--dry-run", "--results", str(results)), 2, pattern)
        assert f"{case}.yaml" in line, line
    broken = tmp / "broken.yaml"
    broken.write_text("name: x\ndatasets: [\n")
    error_line(run_cli("bench", str(broken), "--dry-run"), 2, r"broken.yaml: not a readable YAML file")
    assert not results.exists() and not (tmp.parent / "x").exists()
    from tdsg_learning.experiments.config import load_config

    ok = tmp / "ok.yaml"
    ok.write_text(yaml.safe_dump({**BENCH, "compute": {"minutes": 1, "rates": "r.json"}}))
    assert load_config(ok).compute is not None


def case_minutes_finite(w: World, tmp: Path) -> None:
    """Smaller item: `--minutes inf` (the first stage never ended) and `nan` are refused before the
    run directory exists; a bench `minutes: .inf` likewise."""
    import yaml

    for value in ("inf", "nan"):
        argv = ["train", "--dataset", str(w.data), "--env", ENV, "--preset", "tiny", "--method", "gcbc",
                "--minutes", value, "--out", str(tmp / "run"), "--no-progress"]  # fmt: skip
        error_line(run_cli(*argv), 2, rf"--minutes {value}: must be a finite number > 0")
        assert not (tmp / "run").exists()
    cfg = tmp / "inf.yaml"
    cfg.write_text(yaml.safe_dump({**BENCH, "minutes": float("inf")}))
    error_line(run_cli("bench", str(cfg), "--dry-run"), 2, r"inf.yaml: minutes must be a finite number > 0")


CASES: dict[str, Callable[[World, Path], None]] = {
    "run-lock": case_run_lock,
    "map-image-absolute": _map_copy_case("absolute"),
    "map-image-subdir": _map_copy_case("subdir"),
    "map-image-parent": _map_copy_case("parent"),
    "map-old-copy-refused": case_map_old_copy_refused,
    "convert-env-contradicts-bag": case_convert_env,
    "map-far-refused": case_map_far_refused,
    "map-far-kept": case_map_far_kept,
    "large-map-suite": case_large_map_suite,
    "bench-config-strict": case_bench_strict,
    "minutes-finite": case_minutes_finite,
}


@pytest.mark.parametrize("case", list(CASES))
def test_reliability_item(case: str, world: World, tmp_path: Path) -> None:
    CASES[case](world, tmp_path)
