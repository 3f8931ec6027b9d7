"""Every bad input to the `tdsg` CLI (issue 13): exit 2, one stderr line naming what is wrong, no output.

Each case runs the real CLI as a subprocess on real files (a collected bag, its dataset, a
trained tiny run, and damaged copies of them) and checks the exit code, that stderr is one
line (no traceback) naming the file/field/topic/flag, and that the output it was asked to
write does not exist afterwards.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from cli_harness import error_line, read_only_dir, run_cli

ENV = "pointmaze-medium"


@dataclass
class World:
    root: Path
    bag: Path  # a `tdsg collect` bag
    data: Path  # its dataset
    run: Path  # a finished tiny TDSG run trained on it

    def copy_bag(self, name: str, edit: Callable[[Path], None]) -> Path:
        dst = self.root / name
        if not dst.exists():
            shutil.copytree(self.bag, dst)
            edit(dst)
        return dst

    def copy_run(self, name: str, edit: Callable[[Path], None]) -> Path:
        dst = self.root / name
        if not dst.exists():
            shutil.copytree(self.run, dst)
            edit(dst)
        return dst

    def file(self, name: str, content: str | bytes) -> Path:
        p = self.root / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
        return p

    def dataset(self, name: str, columns: slice | None = None, extra: int = 0) -> Path:
        from tdsg_learning.data import dataset as ds

        d = ds.load(self.data)
        obs = d.observations[:, columns] if columns is not None else d.observations
        if extra:
            obs = np.hstack([obs, obs[:, :extra]])
        p = self.root / name
        ds.save(ds.Dataset(obs, d.actions, d.terminals, {"env": ENV}), p)
        return p


@pytest.fixture(scope="module")
def world(tmp_path_factory, one_torch_thread) -> World:
    from tdsg_learning.agents import tdsg
    from tdsg_learning.data import dataset as ds
    from tdsg_learning.training import trainer
    from tdsg_ros.bag.collect import CollectConfig, collect
    from tdsg_ros.bag.convert import convert

    root = tmp_path_factory.mktemp("bad_inputs")
    bag, data, run = root / "bag", root / "data.npz", root / "run"
    collect(CollectConfig(env=ENV, steps=400, episode_steps=200, seed=1), bag)
    convert(bag, data)
    cfg = tdsg.config_for("tiny", ENV, psi_steps=20, vae_steps=10, rl_steps=20, anchor_delta=3.0)
    opts = trainer.TrainOptions(progress=False, tensorboard=False, log_every=10, checkpoint_every=10)
    trainer.train(run, tdsg, cfg, ds.load(data), ENV, "tiny", options=opts, dataset_path=str(data))
    return World(root, bag, data, run)


def _edit_yaml(path: Path, change: Callable[[dict], object]) -> None:
    raw = yaml.safe_load(path.read_text())
    out = change(raw)
    path.write_text(yaml.safe_dump(raw if out is None else out))


def _meta(change: Callable[[dict], None]) -> Callable[[Path], None]:
    def edit(bag: Path) -> None:
        _edit_yaml(bag / "metadata.yaml", lambda raw: change(raw["rosbag2_bagfile_information"]))

    return edit


def _set(d: dict, key: str, value: object) -> None:
    d[key] = value


def _config(change: Callable[[dict], None]) -> Callable[[Path], None]:
    def edit(run: Path) -> None:
        rec = json.loads((run / "config.json").read_text())
        change(rec)
        (run / "config.json").write_text(json.dumps(rec))

    return edit


def _truncate(name: str, keep: int) -> Callable[[Path], None]:
    return lambda run: (run / name).write_bytes((run / name).read_bytes()[:keep])


def _train(w: World, out: Path, *extra: str, data: Path | None = None, env: str = ENV) -> list[str]:
    return ["train", "--dataset", str(data or w.data), "--env", env, "--preset", "tiny", "--out", str(out),
            "--no-progress", "--threads", "1", *extra]  # fmt: skip


def _eval(run: Path, *extra: str) -> list[str]:
    return ["eval", str(run), "--episodes", "1", "--no-render", "--no-figure", "--workers", "1", *extra]


def _map(w: World, name: str, change: Callable[[dict], None]) -> Path:
    from tdsg_ros.bag.fields import DEFAULT_MAP

    raw = json.loads(json.dumps(DEFAULT_MAP))
    change(raw)
    return w.file(name, yaml.safe_dump(raw))


def _convert(bag: Path, out: Path, *extra: str) -> list[str]:
    return ["bag", "convert", str(bag), "--out", str(out), "--no-progress", *extra]


def _info(bag: Path) -> list[str]:
    return ["bag", "info", str(bag), "--no-progress"]


def _with_map(w: World, name: str, change: Callable[[dict], None], out: Path) -> list[str]:
    return _convert(w.bag, out, "--map", str(_map(w, name, change)))


def _write(name: str, text: str) -> Callable[[Path], None]:
    return lambda d: (d / name).write_text(text)


def _collect(out: Path, *extra: str) -> list[str]:
    return ["collect", *extra, "--out", str(out), "--no-progress"]


TOPICS = "topics_with_message_count"
MAGIC_THEN_GARBAGE = b"\x89MCAP0\r\n" + bytes(range(7, 250)) * 40

# Each case: (world, tmp dir) -> (argv, pattern the one error line must match, paths that must not exist).
Case = Callable[[World, Path], tuple[list[str], str, list[Path]]]
# fmt: off
CASES: dict[str, Case] = {
    # -- tdsg train: --set values and config fields, env and dataset, run directory ----------------------
    "train-set-bool-string": lambda w, t: (
        _train(w, t / "o", "--set", "use_anchors=False"), r"use_anchors.*'False'.*true or false", [t / "o"]),
    "train-set-bool-int": lambda w, t: (
        _train(w, t / "o", "--set", "use_anchors=1"), r"use_anchors.*true or false", [t / "o"]),
    "train-set-negative-steps": lambda w, t: (
        _train(w, t / "o", "--set", "psi_steps=-1"), r"psi_steps.*= -1: must be >= 1", [t / "o"]),
    "train-set-batch-abc": lambda w, t: (
        _train(w, t / "o", "--set", "batch_size=abc"), r"batch_size.*'abc'.*an integer", [t / "o"]),
    "train-set-batch-zero": lambda w, t: (
        _train(w, t / "o", "--set", "batch_size=0"), r"batch_size.*= 0: must be >= 1", [t / "o"]),
    "train-set-hidden-int": lambda w, t: (
        _train(w, t / "o", "--set", "hidden=5"), r"hidden.*a list of integers", [t / "o"]),
    "train-set-lr-nan": lambda w, t: (
        _train(w, t / "o", "--set", "lr=NaN"), r"'lr'.*finite number", [t / "o"]),
    "train-set-goal-mix": lambda w, t: (
        _train(w, t / "o", "--set", "psi_p_random=0.5"), r"psi_p_\*.*must sum to 1", [t / "o"]),
    "train-set-direction": lambda w, t: (
        _train(w, t / "o", "--set", "direction=sideways"), r"tdsg config: direction .*one of.*'sideways'",
        [t / "o"]),
    "train-set-lr-decay-under-minutes": lambda w, t: (
        _train(w, t / "o", "--set", "lr_decay_last=0.2", "--minutes", "1"),
        r"lr_decay_last 0.2: needs fixed step counts.*--steps-budget", [t / "o"]),
    "train-set-ema-start-alone": lambda w, t: (
        _train(w, t / "o", "--set", "actor_ema_start=0.5"), r"actor_ema_start 0.5: needs actor_ema > 0",
        [t / "o"]),
    "train-set-unknown": lambda w, t: (
        _train(w, t / "o", "--set", "no_such_field=1"), r"no_such_field.*unknown field", [t / "o"]),
    "train-baseline-steps": lambda w, t: (
        _train(w, t / "o", "--method", "gcbc", "--set", "steps=0"), r"'steps' = 0: must be >= 1", [t / "o"]),
    "train-method-private": lambda w, t: (
        _train(w, t / "o", "--method", "_baseline"), r"--method: invalid choice: '_baseline'", [t / "o"]),
    "train-env-unknown": lambda w, t: (
        _train(w, t / "o", env="pointmaze-foo"), r"--env: unknown environment 'pointmaze-foo'", [t / "o"]),
    "train-obs-6-columns": lambda w, t: (
        _train(w, t / "o", data=w.dataset("d6.npz", extra=2)),
        r"d6.npz: observations have 6 columns.*observes 4", [t / "o"]),
    "train-obs-3-columns": lambda w, t: (
        _train(w, t / "o", data=w.dataset("d3.npz", columns=slice(0, 3))),
        r"d3.npz: observations have 3 columns", [t / "o"]),
    "train-env-mismatch": lambda w, t: (
        _train(w, t / "o", env="pointmaze-large"), r"recorded on 'pointmaze-medium'", [t / "o"]),
    "train-dataset-garbage": lambda w, t: (
        _train(w, t / "o", data=w.file("garbage.npz", b"not a zip file")),
        r"garbage.npz: cannot read", [t / "o"]),
    "train-out-is-a-file": lambda w, t: (
        _train(w, w.file("plainfile", "x")), r"plainfile: exists and is not a directory", []),
    "train-out-holds-a-run": lambda w, t: (
        _train(w, w.run), r"already holds a run \(use --resume", []),
    "train-threads-zero": lambda w, t: (
        _train(w, t / "o", "--threads", "0"), r"--threads 0: must be >= 1", [t / "o"]),
    "train-seed-negative": lambda w, t: (
        _train(w, t / "o", "--seed", "-1"), r"--seed -1: must be >= 0", [t / "o"]),
    # -- tdsg collect ------------------------------------------------------------------------------------
    "collect-episode-steps-zero": lambda w, t: (
        _collect(t / "b", "--steps", "10", "--episode-steps", "0"),
        r"--episode-steps must be >= 2, got 0", [t / "b"]),
    "collect-steps-zero": lambda w, t: (
        _collect(t / "b", "--steps", "0"), r"--steps must be >= 1", [t / "b"]),
    "collect-env-unknown": lambda w, t: (
        _collect(t / "b", "--env", "pointmaze-foo", "--steps", "10"), r"pointmaze-foo", [t / "b"]),
    "collect-seed-negative": lambda w, t: (
        _collect(t / "b", "--steps", "10", "--seed", "-2"), r"--seed -2: must be >= 0", [t / "b"]),
    "collect-out-exists": lambda w, t: (
        _collect(w.bag, "--steps", "10"), r"bag output .*bag exists already", []),
    # -- tdsg bag info / convert: metadata.yaml, tdsg.json, topic maps, MCAP, --out ----------------------
    "bag-metadata-paths-int": lambda w, t: (
        _info(w.copy_bag("m1", _meta(lambda m: _set(m, "relative_file_paths", 5)))),
        r"m1/metadata.yaml: field 'relative_file_paths' must be a list", []),
    "bag-metadata-topics-str": lambda w, t: (
        _convert(w.copy_bag("m2", _meta(lambda m: _set(m, TOPICS, "many"))), t / "d.npz"),
        rf"m2/metadata.yaml: field '{TOPICS}' must be a list", [t / "d.npz"]),
    "bag-metadata-count-str": lambda w, t: (
        _convert(w.copy_bag("m3", _meta(lambda m: _set(m[TOPICS][0], "message_count", "x"))), t / "d.npz"),
        rf"m3/metadata.yaml: field '{TOPICS}\[0\].message_count' must be an integer", [t / "d.npz"]),
    "bag-metadata-mode-list": lambda w, t: (
        _info(w.copy_bag("m4", _meta(lambda m: _set(m, "compression_mode", [1])))),
        r"m4/metadata.yaml: field 'compression_mode' must be a string", []),
    "bag-metadata-not-a-mapping": lambda w, t: (
        _info(w.copy_bag("m5", _write("metadata.yaml", "- 1\n- 2\n"))),
        r"m5/metadata.yaml: not a rosbag2 metadata file", []),
    "bag-sidecar-garbage": lambda w, t: (
        _convert(w.copy_bag("s1", _write("tdsg.json", "{not json")), t / "d.npz"),
        r"s1/tdsg.json: not a readable JSON file", [t / "d.npz"]),
    "bag-sidecar-fields-int": lambda w, t: (
        _convert(w.copy_bag("s2", _write("tdsg.json", '{"observation_fields": 5}')), t / "d.npz"),
        r"s2/tdsg.json: field 'observation_fields' must be a list of strings", [t / "d.npz"]),
    "map-gap-abc": lambda w, t: (
        _with_map(w, "gap.yaml", lambda m: _set(m, "gap", "abc"), t / "d.npz"),
        r"gap.yaml: 'gap' must be a number, got 'abc'", [t / "d.npz"]),
    "map-names-int": lambda w, t: (
        _with_map(w, "names.yaml", lambda m: _set(m["observation"][0], "names", 5), t / "d.npz"),
        r"names.yaml: observation\[0\]: 'names' must be a list of column names, got 5", [t / "d.npz"]),
    "map-fields-int": lambda w, t: (
        _with_map(w, "fields.yaml", lambda m: _set(m["action"], "fields", 5), t / "d.npz"),
        r"fields.yaml: action: 'fields' must be a list of field paths", [t / "d.npz"]),
    "map-min-length-float": lambda w, t: (
        _with_map(w, "minlen.yaml", lambda m: _set(m, "min_length", 1.5), t / "d.npz"),
        r"minlen.yaml: 'min_length' must be an integer", [t / "d.npz"]),
    "convert-gap-negative": lambda w, t: (
        _convert(w.bag, t / "d.npz", "--gap", "-1"),
        r"--gap -1.0: must be a finite number > 0", [t / "d.npz"]),
    "convert-env-unknown": lambda w, t: (
        _convert(w.bag, t / "d.npz", "--env", "pointmaze-foo"), r"--env: unknown environment 'pointmaze-foo'",
        [t / "d.npz"]),
    "convert-out-is-a-directory": lambda w, t: (
        _convert(w.bag, w.root), r"--out .*: is a directory", []),
    "convert-out-not-npz": lambda w, t: (
        _convert(w.bag, t / "d.txt"), r"--out .*d.txt: a dataset file must end in .npz", [t / "d.txt"]),
    "mcap-magic-then-garbage": lambda w, t: (
        _info(w.file("garbage.mcap", MAGIC_THEN_GARBAGE)), r"garbage.mcap: not a valid MCAP file", []),
    # -- tdsg eval: damaged run directories ---------------------------------------------------------------
    "eval-weights-truncated": lambda w, t: (
        _eval(w.copy_run("r1", _truncate("weights.safetensors", 300))),
        r"r1/weights.safetensors: not a readable safetensors file", [w.root / "r1" / "eval.json"]),
    "eval-weights-truncated-2-workers": lambda w, t: (
        _eval(w.copy_run("r1", _truncate("weights.safetensors", 300)), "--workers", "2", "--episodes", "2"),
        r"r1/weights.safetensors: not a readable safetensors file", [w.root / "r1" / "eval.json"]),
    "eval-weights-garbage": lambda w, t: (
        _eval(w.copy_run("r2", lambda r: (r / "weights.safetensors").write_bytes(b"\xff" * 64))),
        r"r2/weights.safetensors: not a readable safetensors file", [w.root / "r2" / "eval.json"]),
    "eval-config-garbage": lambda w, t: (
        _eval(w.copy_run("r3", _write("config.json", "{garbage"))),
        r"r3/config.json: invalid JSON", [w.root / "r3" / "eval.json"]),
    "eval-config-method-private": lambda w, t: (
        _eval(w.copy_run("r4", _config(lambda c: _set(c, "method", "_baseline")))),
        r"r4/config.json: field 'method': unknown method '_baseline'", [w.root / "r4" / "eval.json"]),
    "eval-config-field-type": lambda w, t: (
        _eval(w.copy_run("r5", _config(lambda c: _set(c["config"], "batch_size", "abc")))),
        r"r5/config.json: config field 'batch_size' = 'abc': expected an integer",
        [w.root / "r5" / "eval.json"]),
    "eval-config-not-an-object": lambda w, t: (
        _eval(w.copy_run("r6", _write("config.json", "[1, 2]"))),
        r"r6/config.json: expected a JSON object", [w.root / "r6" / "eval.json"]),
    "eval-anchors-garbage": lambda w, t: (
        _eval(w.copy_run("r7", lambda r: (r / "anchors.npz").write_bytes(b"PK\x03\x04 not really"))),
        r"r7/anchors.npz: not a readable .npz file", [w.root / "r7" / "eval.json"]),
    "eval-no-weights": lambda w, t: (
        _eval(w.copy_run("r8", lambda r: (r / "weights.safetensors").unlink())),
        r"r8/weights.safetensors: no weights", [w.root / "r8" / "eval.json"]),
    "eval-episodes-zero": lambda w, t: (
        _eval(w.run, "--episodes", "0", "--out", str(t / "e.json")),
        r"--episodes 0: must be >= 1", [t / "e.json"]),
    "eval-set-not-deployment": lambda w, t: (
        _eval(w.run, "--set", "lr=0.1", "--out", str(t / "e.json")),
        r"--set lr: not a deployment setting of tdsg \(those: direct_goal\b.*\)", [t / "e.json"]),
    "eval-set-bad-value": lambda w, t: (
        _eval(w.run, "--set", "direct_goal=often", "--out", str(t / "e.json")),
        r"direct_goal.*'often'.*true or false", [t / "e.json"]),
    "eval-seed-negative": lambda w, t: (
        _eval(w.run, "--seed", "-1", "--out", str(t / "e.json")), r"--seed -1: must be >= 0", [t / "e.json"]),
    "diagnose-k-zero": lambda w, t: (
        ["diagnose", str(w.run), "--k", "0", "--out", str(t / "d.json")],
        r"--k 0: must be >= 1", [t / "d.json"]),
    "eval-env-unknown": lambda w, t: (
        _eval(w.run, "--env", "pointmaze-foo", "--out", str(t / "e.json")),
        r"unknown environment 'pointmaze-foo'", [t / "e.json"]),
    # -- tdsg ros (fails before any node starts) ----------------------------------------------------------
    "ros-eval-config-garbage": lambda w, t: (
        ["ros", "eval", "--run", str(w.copy_run("r3", _write("config.json", "{garbage")))],
        r"r3/config.json: invalid JSON", [w.root / "r3" / "eval-ros.json"]),
    "ros-up-task-out-of-range": lambda w, t: (
        ["ros", "up", "--run", str(w.run), "--task", "9"], r"--task 9: expected 0", []),
}
# fmt: on


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(case: str, world: World, tmp_path: Path) -> None:
    argv, pattern, leftovers = CASES[case](world, tmp_path)
    before = sorted(p.name for p in world.run.iterdir())
    error_line(run_cli(*argv), 2, pattern)
    for p in leftovers:
        assert not p.exists(), f"{case}: left {p}"
    assert sorted(p.name for p in world.run.iterdir()) == before, f"{case}: changed {world.run}"


@pytest.mark.parametrize("cmd", ["collect", "convert"])
def test_read_only_out_is_one_line_and_creates_nothing(cmd: str, world: World, tmp_path: Path) -> None:
    with read_only_dir(tmp_path / "ro") as ro:
        if cmd == "collect":
            argv = _collect(ro / "bag", "--steps", "10", "--episode-steps", "5")
        else:
            argv = _convert(world.bag, ro / "d.npz")
        line = error_line(run_cli(*argv), 2, str(ro))
        assert "Permission denied" in line or "Operation not permitted" in line, line
        assert list(ro.iterdir()) == []


def test_debug_shows_the_traceback_and_the_hint_line_format(tmp_path: Path) -> None:
    from tdsg_ros.cli import errors

    proc = run_cli("--debug", "collect", "--steps", "0", "--out", str(tmp_path / "b"))
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "--steps must be >= 1" in proc.stderr
    proc = run_cli("collect", "--steps", "0", "--out", str(tmp_path / "b"), "--debug")  # anywhere on the line
    assert "Traceback" in proc.stderr
    # What the top-level handler prints for an exception no subcommand handles (a bug): one line, exit 1.
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        code = errors.unexpected("tdsg x", RuntimeError("boom\nsecond line"))
    assert code == 1
    assert buf.getvalue() == f"tdsg x: error: RuntimeError: boom | second line ({errors.DEBUG_HINT})\n"


def test_every_bench_config_override_is_a_valid_config_value() -> None:
    """The bench YAMLs' overrides pass the same checks as `--set` (a typo fails at load, not mid-bench)."""
    from cli_harness import REPO

    from tdsg_learning.experiments import config as bench_config
    from tdsg_ros.cli import bench

    paths = sorted((REPO / "configs" / "bench").glob("*.yaml"))
    assert paths
    for path in paths:
        bench.check_overrides(bench_config.load_config(path), str(path))


def test_bench_config_with_a_bad_override_is_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "bench.yaml"
    cfg.write_text(
        "name: t\npreset: tiny\ndatasets:\n  - {name: d, env: pointmaze-medium, path: d.npz}\n"
        "methods:\n  - {method: tdsg, overrides: {use_anchors: 'False'}}\n"
    )
    pattern = r"bench.yaml: method tdsg, dataset d: config field 'use_anchors'"
    error_line(run_cli("bench", str(cfg), "--dry-run"), 2, pattern)
    cfg.write_text(cfg.read_text().replace("method: tdsg", "method: _baseline"))
    pattern = r"bench.yaml: method _baseline: unknown method '_baseline'"
    error_line(run_cli("bench", str(cfg), "--dry-run"), 2, pattern)
    # A time-budgeted job cannot take an option that needs the stage's length: refused at load.
    row = "method: gcbc, overrides: {lr_decay_last: 0.2}"
    cfg.write_text(cfg.read_text().replace("preset: tiny", "preset: tiny\nminutes: 5").replace(
        "method: _baseline, overrides: {use_anchors: 'False'}", row))
    pattern = r"bench.yaml: method gcbc, dataset d: lr_decay_last 0.2: needs fixed step counts"
    error_line(run_cli("bench", str(cfg), "--dry-run"), 2, pattern)
