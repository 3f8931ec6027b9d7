"""Issue 31, reliability second round, the remaining items: one case per item, each the item's
reproduction on real files and real CLI subprocesses, then the expected one line / exit code /
unchanged data. (Items 1-7 are in test_reliability2.py.)

Items: out-of-order MCAP chunks merged, file errors naming the file (truncated .npz, malformed
bench YAML), temp files swept and fsynced, --resume checking env and map, dataset actions outside
the env's bounds, chunk sizes capped before decompression, per-env eval file names, map notes
printed, Ray's private instance on loopback, progress as lines in a log.

Long module: twelve cases, each with the reproduction it needs (crafted MCAP chunks, a SIGKILLed
checkpoint write, a Ray socket probe), sharing one module-scoped world (bags written in and out of
order, a trained run) that is too slow to build once per file.
"""

from __future__ import annotations

import json
import random
import re
import shutil
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from cli_harness import REPO, error_line, run_cli

ENV = "pointmaze-umaze"


@dataclass
class World:
    root: Path
    data: Path  # a small umaze dataset
    bag: Path  # a `tdsg collect` bag of pointmaze-medium, one chunk
    chunked: Path  # the same messages in file order, in many small chunks
    shuffled: Path  # ... with the chunks' blocks written in a shuffled order
    reference: Path  # `bag convert` of `bag`: what every rewrite must convert to
    plain: Path  # `data` without metadata (as OGBench files come): no env recorded
    run: Path  # a GCBC run trained on `plain` for pointmaze-umaze (tiny, 20 steps)


def _messages(bag: Path) -> tuple[list[tuple[int, str, bytes]], dict]:
    """(log time, topic, CDR) of every message in file order, and metadata.yaml's custom_data."""
    from tdsg_ros.bag.read import McapScanner, resolve

    source = resolve(bag)
    scanner = McapScanner(source.files)
    msgs = [(t, scanner.channels[c].topic, bytes(b)) for batch in scanner.batches() for t, c, b in batch]
    return msgs, dict((source.metadata or {}).get("custom_data") or {})


def _rewrite(src: Path, dst: Path, blocks: list[list[tuple[int, str, bytes]]], custom: dict) -> None:
    """Write `blocks` of messages in the order given, into chunks of ~2 KB, beside src's tdsg.json."""
    from tdsg_ros.bag import write

    topics = sorted({topic for block in blocks for _, topic, _ in block})
    chunk_bytes, write._CHUNK_BYTES = write._CHUNK_BYTES, 2048  # many chunks from a small bag
    try:
        with write.BagWriter(dst, topics, custom_data=custom) as w:
            for block in blocks:
                for t, topic, data in block:
                    w.write_raw(topic, data, t)
    finally:
        write._CHUNK_BYTES = chunk_bytes
    shutil.copy2(src / "tdsg.json", dst / "tdsg.json")


def _blocks(msgs: list[tuple[int, str, bytes]], n: int) -> list[list[tuple[int, str, bytes]]]:
    """Consecutive runs of ~n messages, cut only where the log time changes (a lockstep step's
    observation and command share a stamp; their file order is their order)."""
    out: list[list[tuple[int, str, bytes]]] = [[]]
    for i, m in enumerate(msgs):
        if len(out[-1]) >= n and m[0] != msgs[i - 1][0]:
            out.append([])
        out[-1].append(m)
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    from tdsg_fixtures import saved_maze_dataset

    from tdsg_ros.bag.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("reliability2b")
    data = saved_maze_dataset(root / "data.npz", ENV, trajectories=4, steps=100)
    collect(CollectConfig(env="pointmaze-medium", steps=400, episode_steps=100, seed=1), root / "bag")
    msgs, custom = _messages(root / "bag")
    blocks = _blocks(msgs, 40)
    _rewrite(root / "bag", root / "chunked", blocks, custom)
    shuffled = blocks[:]
    random.Random(3).shuffle(shuffled)
    assert shuffled != blocks
    _rewrite(root / "bag", root / "shuffled", shuffled, custom)
    ref = root / "ref.npz"
    assert run_cli("bag", "convert", str(root / "bag"), "--out", str(ref), "--no-progress").returncode == 0
    plain = root / "plain.npz"
    with np.load(data) as z:
        np.savez(plain, **{k: z[k] for k in ("observations", "actions", "terminals")})
    run = root / "run"
    proc = run_cli(*_train(plain, run))
    assert proc.returncode == 0, proc.stderr
    return World(root, data, root / "bag", root / "chunked", root / "shuffled", ref, plain, run)


def _train(data: Path, out: Path, *extra: str, env: str = ENV) -> list[str]:
    """A `tdsg train` of GCBC for a few steps (seconds): the plumbing, not the policy."""
    return ["train", "--dataset", str(data), "--env", env, "--preset", "tiny", "--method", "gcbc",
            "--set", "steps=20", "--steps-budget", "--out", str(out), "--no-progress", "--threads", "1",
            *extra]  # fmt: skip


def _same_rows(a: Path, b: Path) -> None:
    from tdsg_learning.data import dataset

    da, db = dataset.load(a), dataset.load(b)
    for key in ("observations", "actions", "terminals"):
        np.testing.assert_array_equal(getattr(da, key), getattr(db, key), err_msg=key)


def case_shuffled_chunks(w: World, tmp: Path) -> None:
    """Item a: a valid bag whose chunks are out of log-time order converts to all of its rows, in
    log-time order: the same dataset as the bag written in order (it used to keep 13 of 2,000)."""
    for bag in (w.chunked, w.shuffled):
        out = tmp / f"{bag.name}.npz"
        proc = run_cli("bag", "convert", str(bag), "--out", str(out), "--no-progress")
        assert proc.returncode == 0, proc.stderr
        _same_rows(out, w.reference)
    from tdsg_ros.bag import order
    from tdsg_ros.bag.read import McapScanner, resolve

    files = resolve(w.shuffled).files
    assert order.release_plan(resolve(w.chunked).files) is None  # in order: read as before
    assert order.release_plan(files) is not None
    scanner = McapScanner(files)
    stamps = [t for batch in scanner.batches() for t, _, _ in batch]
    assert scanner.state.chunks >= 10 and scanner.state.merged
    assert stamps == sorted(stamps) and len(stamps) == len(_messages(w.bag)[0])


def case_lying_chunk_header(w: World, tmp: Path) -> None:
    """Item a, the merge's one assumption: a chunk whose header starts later than its first message
    (not valid MCAP) cannot be placed in log-time order; convert refuses it in one line naming the
    file, instead of yielding a message out of order."""
    mcap = next(w.shuffled.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    pos = _chunk_records(bytes(data))[-1][0]  # the file's last chunk ...
    ends = [struct.unpack_from("<Q", data, p + 17)[0] for p, _ in _chunk_records(bytes(data))]
    assert ends[-1] < max(ends)  # ... is not the last in time (the blocks were shuffled)
    struct.pack_into("<Q", data, pos + 9, 1 << 62)  # ... and claims to start after everything
    bad = tmp / "lying"
    bad.mkdir()
    (bad / mcap.name).write_bytes(bytes(data))
    error_line(run_cli("bag", "convert", str(bad), "--out", str(tmp / "d.npz"), "--no-progress", "--env",
                       "pointmaze-medium"), 2,
               rf"{re.escape(str(bad / mcap.name))} \(record ending at byte \d+\): a message at log time "
               r"\d+ ns comes after .*start time is later than its first message")  # fmt: skip
    assert not (tmp / "d.npz").exists()


def _chunk_records(data: bytes) -> list[tuple[int, int]]:
    """(offset, record length) of every Chunk record of an MCAP file, walking its records."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op in (0x0F, 0x02):  # data end, footer
            break
        if op == 0x06:
            out.append((pos, length))
        pos += 9 + length
    return out


def _patched_chunk(mcap: Path, dst: Path, usize: int | None = None, lz4_pad: int = 0) -> None:
    """Copy `mcap` with its last chunk's declared uncompressed size set to `usize`, or its records
    re-compressed with lz4 plus `lz4_pad` zero bytes the header does not count (a bomb)."""
    import lz4.frame
    import zstandard

    data = bytearray(mcap.read_bytes())
    pos, length = _chunk_records(bytes(data))[-1]
    body = bytes(data[pos + 9 : pos + 9 + length])
    start, end, size, crc = struct.unpack_from("<QQQI", body, 0)
    (n_kind,) = struct.unpack_from("<I", body, 28)
    kind = body[32 : 32 + n_kind].decode()
    (n_data,) = struct.unpack_from("<Q", body, 32 + n_kind)
    records = body[40 + n_kind : 40 + n_kind + n_data]
    assert kind == "zstd"
    if usize is not None:
        size = usize
    if lz4_pad:
        raw = zstandard.ZstdDecompressor().decompress(records, max_output_size=size)
        kind, records = "lz4", lz4.frame.compress(raw + bytes(lz4_pad))
    new = struct.pack("<QQQI", start, end, size, crc) + struct.pack("<I", len(kind)) + kind.encode()
    new += struct.pack("<Q", len(records)) + records
    data[pos : pos + 9 + length] = struct.pack("<BQ", 0x06, len(new)) + new
    dst.mkdir()
    dst.joinpath(mcap.name).write_bytes(bytes(data))


def case_chunk_size_capped(w: World, tmp: Path) -> None:
    """Item f: a chunk header declaring 3 GiB is refused before decompression (the reason names the
    cap), an lz4 chunk that inflates past its declared size stops at it; in a plain convert each is
    skipped and listed naming the file, with --strict each is one line naming the file, exit 2."""
    mcap = next(w.chunked.glob("*.mcap"))
    cases = {
        "huge": (dict(usize=3 << 30), r"declares 3221225472 bytes uncompressed, more than the 1024 MiB"),
        "bomb": (dict(lz4_pad=64 << 20), r"decompresses to more than the \d+ bytes its header declares"),
    }
    for name, (patch, reason) in cases.items():
        bag = tmp / name
        _patched_chunk(mcap, bag, **patch)
        out = tmp / f"{name}.npz"
        proc = run_cli("bag", "convert", str(bag), "--out", str(out), "--no-progress", "--env",
                       "pointmaze-medium")  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        listed = [ln for ln in proc.stdout.splitlines() if ln.startswith("  ") and str(bag) in ln]
        assert len(listed) == 1 and re.search(reason, listed[0]), proc.stdout
        error_line(run_cli("bag", "convert", str(bag), "--out", str(tmp / "s.npz"), "--strict",
                           "--no-progress", "--env", "pointmaze-medium"), 2,
                   rf"{re.escape(str(bag))}.*{reason}")  # fmt: skip
    # The cap is checked before the codec sees the data: garbage declared 2^40 bytes is not decoded.
    from tdsg_ros.bag import codec

    with pytest.raises(codec.Corrupt, match=r"declares 1099511627776 bytes uncompressed"):
        codec.decompress("zstd", b"not zstd", 1 << 40, "x.mcap")


def case_progress_lines(w: World, tmp: Path) -> None:
    """Item j: on a pipe, progress is whole lines, one per 5% (or 10 s), never carriage-return
    frames (a 1M-step collection wrote thousands of bar frames into its log); on a TTY it stays a
    tqdm bar."""
    import io
    import subprocess
    import sys

    # Bytes, not text: text mode would turn every carriage return into a newline.
    proc = subprocess.run([sys.executable, "-m", "tdsg_ros.cli", "collect", "--env", "pointmaze-medium",
                           "--steps", "2000", "--episode-steps", "100", "--out", str(tmp / "bag")],
                          cwd=REPO, capture_output=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert b"\r" not in proc.stderr, proc.stderr[-500:]
    stderr = proc.stderr.decode()
    lines = [ln for ln in stderr.splitlines() if ln.startswith("collect pointmaze-medium")]
    assert 15 <= len(lines) <= 22, stderr  # 20 steps of 5% (+ time-based ones, + the close)
    assert re.match(r"collect pointmaze-medium navigate: 2000/2000 step \(100%\), \d+ s, ", lines[-1])
    # Time-based lines while a job advances slowly: a fake clock, 3 s per update, no total.
    from tdsg_learning.util import progress

    now = [0.0]
    out = io.StringIO()
    bar = progress.LineProgress(desc="scan", unit="B", stream=out, clock=lambda: now[0])
    for _ in range(10):
        now[0] += 3.0
        bar.update(100)
    bar.close()
    # A line once 10 s have passed since the last (at 12 s and 24 s), and the final one on close.
    assert out.getvalue().splitlines() == ["scan: 400 B, 12 s, 33.3 B/s", "scan: 800 B, 24 s, 33.3 B/s",
                                           "scan: 1000 B, 30 s, 33.3 B/s"]  # fmt: skip

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    from tqdm import tqdm

    assert isinstance(progress.bar(total=3, stream=Tty()), tqdm)
    assert isinstance(progress.bar(total=3, stream=io.StringIO()), progress.LineProgress)


def case_file_errors_name_the_file(w: World, tmp: Path) -> None:
    """Item b: a truncated dataset .npz (cut in half, or with damaged bytes inside) and malformed
    bench YAMLs give one line naming the file and exit 2 (the .npz gave a BadZipFile traceback,
    exit 1); no run directory is created."""
    raw = w.data.read_bytes()
    damaged = bytearray(raw)
    damaged[len(raw) // 3 : len(raw) // 3 + 64] = bytes(64)
    for name, content in (("half.npz", raw[: len(raw) // 2]), ("tail.npz", raw[:-30]),
                          ("crc.npz", bytes(damaged))):  # fmt: skip
        (tmp / name).write_bytes(content)
        error_line(run_cli(*_train(tmp / name, tmp / "run")), 2,
                   rf"{re.escape(str(tmp / name))}: cannot read .npz, truncated or damaged")  # fmt: skip
        assert not (tmp / "run").exists()
    for name, text in (("tab.yaml", "name: x\n\tdatasets: []\n"), ("list.yaml", "- a\n- b\n")):
        (tmp / name).write_text(text)
        error_line(run_cli("bench", str(tmp / name), "--dry-run", "--results", str(tmp / "res")), 2,
                   rf"{re.escape(str(tmp / name))}: (not a readable YAML|expected a mapping)")  # fmt: skip
    assert not (tmp / "res").exists()


KILL_AT_CHECKPOINT = """
import os, signal, sys
real = os.replace
def replace(src, dst, *a, **k):
    if str(dst).endswith("latest.pt"):  # the checkpoint is written, its rename not done
        os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
from tdsg_ros.cli import main
sys.exit(main(sys.argv[1:]))
"""


def case_temps_swept(w: World, tmp: Path) -> None:
    """Item c: a SIGKILL between a checkpoint's write and its rename leaves checkpoints/
    .latest.pt.*.tmp (it stayed for ever); the next start in the run removes it, and a snapshot
    being built, naming them in one line, and keeps an evaluation's temp file (one may be running)."""
    import subprocess
    import sys

    run = tmp / "run"
    argv = _train(w.data, run)
    proc = subprocess.run([sys.executable, "-c", KILL_AT_CHECKPOINT, *argv], cwd=REPO, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert proc.returncode == -9, proc.stderr
    left = list((run / "checkpoints").glob(".latest.pt.*.tmp"))
    assert len(left) == 1 and left[0].stat().st_size > 0
    (run / "snapshots" / ".step_10.tmp4242").mkdir(parents=True)
    (run / "snapshots" / ".step_10.tmp4242" / "weights.safetensors").write_bytes(b"half")
    evaluating = run / ".eval.json.abcd1234.tmp"
    evaluating.write_text("{")
    proc = run_cli(*_train(w.data, run))
    assert proc.returncode == 0, proc.stderr
    assert not left[0].exists() and not (run / "snapshots" / ".step_10.tmp4242").exists()
    assert evaluating.exists() and (run / "checkpoints" / "latest.pt").is_file()
    line = next(ln for ln in proc.stderr.splitlines() if "temp file" in ln)
    assert f"{run}: removed 2 temp file(s)" in line and left[0].name in line, line


def case_fsync_before_replace(w: World, tmp: Path) -> None:
    """Item c: every atomic write (JSON, torch checkpoint, safetensors weights, .npz artifacts and
    datasets) flushes its temp file to disk before the rename and the directory after it."""
    import os

    import torch
    from tdsg_fixtures import maze_dataset

    from tdsg_learning.data import dataset
    from tdsg_learning.training import rundir
    from tdsg_learning.util import atomic

    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst) -> None:  # noqa: ANN001 - os.replace's own signature
        events.append(("replace", str(src)))
        real_replace(src, dst)

    ds = maze_dataset(ENV, trajectories=2, steps=20)
    writes = {
        "a.json": lambda p: atomic.write_json(p, {"a": 1}),
        "latest.pt": lambda p: rundir.torch_save(p, {"x": torch.zeros(3)}),
        "weights.safetensors": lambda p: rundir.save_weights(p, {"net": torch.nn.Linear(2, 2)}),
        "anchors.npz": lambda p: rundir.save_npz(p, x=np.zeros(3)),
        "data.npz": lambda p: dataset.save(ds, p),
    }
    os.fsync, os.replace = fsync, replace
    try:
        for name, write in writes.items():
            events.clear()
            write(tmp / name)
            (_, src), = [e for e in events if e[0] == "replace"]
            assert events.index(("fsync", src)) < events.index(("replace", src)), (name, events)
            assert events[-1] == ("fsync", str(tmp)), (name, events)
    finally:
        os.fsync, os.replace = real_fsync, real_replace


def case_resume_checks_env(w: World, tmp: Path) -> None:
    """Item d: `--resume` with another --env, or a --map of another layout, is refused in one line
    naming the run and both envs; nothing in the run changes. The same map from another path (the
    same layout) resumes."""
    run = tmp / "run"
    shutil.copytree(w.run, run)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}
    line = error_line(run_cli(*_train(w.plain, run, "--resume", env="pointmaze-medium")), 2,
                      rf"--resume: {re.escape(str(run))} was trained on pointmaze-umaze, this call names "
                      r"pointmaze-medium")  # fmt: skip
    assert "--env/--map" in line
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"} == before
    a, b = _grid(tmp, "a.txt", GRID_A), _grid(tmp, "b.txt", GRID_B)
    (tmp / "elsewhere").mkdir()
    a2 = Path(shutil.copy(a, tmp / "elsewhere" / "a.txt"))
    map_run = tmp / "map_run"
    assert run_cli(*_train(w.plain, map_run, "--map", str(a), env="pointmaze")).returncode == 0
    error_line(run_cli(*_train(w.plain, map_run, "--resume", "--map", str(b), env="pointmaze")), 2,
               rf"was trained on pointmaze@{re.escape(str(a))}, this call names "
               rf"pointmaze@{re.escape(str(b))}")  # fmt: skip
    proc = run_cli(*_train(w.plain, map_run, "--resume", "--map", str(a2), env="pointmaze"))
    assert proc.returncode == 0, proc.stderr


GRID_A = ["#######", "#.....#", "#.###.#", "#.....#", "#######"]
GRID_B = ["#######", "#.....#", "#.....#", "#.....#", "#######"]
# Left region 7 cells touching the left border, right region 4 cells walled off from it.
NOTED = ["#########", "....#..##", "#...#..##", "#########"]


def _grid(tmp: Path, name: str, layout: list[str]) -> Path:
    path = tmp / name
    path.write_text("\n".join(layout) + "\n")
    return path


def case_actions_bounds(w: World, tmp: Path) -> None:
    """Item e: a dataset whose actions are ±50 for a ±1 point is refused at train time, one line
    naming the file and field; --clip-actions clips (the count reported matches the data) and the
    run is trained on the clipped actions. 2% over the bound (float noise) passes as it is."""
    from tdsg_learning.data import dataset
    from tdsg_learning.training import rundir

    ds = dataset.load(w.data)
    wide = tmp / "wide.npz"
    dataset.save(dataset.Dataset(ds.observations, ds.actions * 50, ds.terminals, ds.metadata), wide)
    n_out = int((np.abs(ds.actions * 50) > 1).sum())
    error_line(run_cli(*_train(wide, tmp / "run")), 2,
               rf"wide.npz: field 'actions' has {n_out} values in \d+ of {len(ds)} rows outside "
               r"pointmaze-umaze's action bounds \[-1, 1\] \(largest \|a\| 50\).*--clip-actions")  # fmt: skip
    assert not (tmp / "run").exists()
    proc = run_cli(*_train(wide, tmp / "run", "--clip-actions"))
    assert proc.returncode == 0, proc.stderr
    assert f"--clip-actions: clipped {n_out} action values of {wide} to [-1, 1]" in proc.stderr
    clipped = np.clip(ds.actions * 50, -1, 1).astype(np.float32)
    record = rundir.read_json(tmp / "run" / "config.json")
    assert record["dataset"]["fingerprint"] == rundir.dataset_fingerprint(ds.observations, clipped,
                                                                          ds.terminals)  # fmt: skip
    near = tmp / "near.npz"
    dataset.save(dataset.Dataset(ds.observations, np.clip(ds.actions, -1, 1) * 1.02, ds.terminals,
                                 ds.metadata), near)  # fmt: skip
    assert run_cli(*_train(near, tmp / "run2")).returncode == 0


def _eval(run: Path, *extra: str) -> list[str]:
    return ["eval", str(run), "--episodes", "1", "--max-steps", "5", "--workers", "1", "--no-render",
            "--no-figure", *extra]  # fmt: skip


def case_eval_per_env_file(w: World, tmp: Path) -> None:
    """Item g: `tdsg eval RUN --env OTHER` writes RUN/eval-OTHER.json (and -random for that set)
    instead of overwriting RUN/eval.json; the run's own env still writes eval.json."""
    run = tmp / "run"
    shutil.copytree(w.run, run)
    assert run_cli(*_eval(run)).returncode == 0
    own = (run / "eval.json").read_bytes()
    other = ["--env", "pointmaze-medium"]
    for extra, name in ((other, "eval-pointmaze-medium.json"),
                        ([*other, "--tasks", "random"], "eval-pointmaze-medium-random.json")):  # fmt: skip
        proc = run_cli(*_eval(run, *extra))
        assert proc.returncode == 0, proc.stderr
        assert f"wrote {run / name}" in proc.stdout
        assert json.loads((run / name).read_text())["env"] == "pointmaze-medium"
        assert (run / "eval.json").read_bytes() == own
    proc = run_cli(*_eval(run, "--env", ENV))
    assert proc.returncode == 0 and f"wrote {run / 'eval.json'}" in proc.stdout, proc.stdout
    # Which env is the run's own: its name, or a map file of the same layout (the same maze).
    from tdsg_learning.envs import registry
    from tdsg_learning.evaluation.evaluate import eval_filename, foreign_env

    layout = registry.maze_geometry(ENV).maze_map
    same = _grid(tmp, "umaze.txt", ["".join("#" if v else "." for v in row) for row in layout])
    assert foreign_env(run, ENV) is None and foreign_env(run, f"pointmaze@{same}") is None
    assert foreign_env(run, "pointmaze-large") == "pointmaze-large"
    assert eval_filename("far", "pointmaze-large") == "eval-pointmaze-large-far.json"


def case_map_notes_printed(w: World, tmp: Path) -> None:
    """Item h: what loading a map changed (4 free cells walled off, a wall ring added) is printed
    when train (stderr, at the start), eval and collect (stdout, with the result) load it; it was
    only in the run's map.json. A refusal on such a map stays one line."""
    grid = _grid(tmp, "noted.txt", NOTED)
    notes = [f"map {grid}: 4 free cells out of reach of the largest free region: walls",
             f"map {grid}: free cells on the border: a wall ring was added around the map"]  # fmt: skip
    runs = {
        "collect": ["collect", "--env", "pointmaze", "--map", str(grid), "--steps", "100", "--episode-steps",
                    "50", "--out", str(tmp / "bag"), "--no-progress"],
        "eval": ["eval", str(tmp / "o"), "--oracle", "--env", "pointmaze", "--map", str(grid), "--episodes",
                 "1", "--max-steps", "5", "--workers", "1", "--no-render", "--no-figure"],
        "train": _train(w.plain, tmp / "run", "--map", str(grid), env="pointmaze"),
    }  # fmt: skip
    for verb, argv in runs.items():
        proc = run_cli(*argv)
        assert proc.returncode == 0, (verb, proc.stderr)
        lines = (proc.stderr if verb == "train" else proc.stdout).splitlines()
        assert all(lines.count(n) == 1 for n in notes), (verb, proc.stdout, proc.stderr)
    error_line(run_cli(*runs["eval"], "--tasks", "far"), 2, r"noted.txt: no free-cell pair is 15")


RAY_SOCKETS = """
import json, os, re, sys, types
from tdsg_learning.experiments import ray_backend

def descendants(root):
    kids = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
            kids.setdefault(ppid, []).append(int(d))
    out, todo = set(), [root]
    while todo:
        p = todo.pop()
        out.add(p)
        todo += kids.get(p, [])
    return out

def listening(cfg, paths, driver):
    # A bench job's body, run as a Ray task: the listening TCP sockets of the driver's process tree.
    import ray
    mine = set()
    for p in descendants(driver):
        try:
            for fd in os.listdir(f"/proc/{p}/fd"):
                m = re.match(r"socket:\\[(\\d+)\\]", os.readlink(f"/proc/{p}/fd/{fd}"))
                if m:
                    mine.add(m.group(1))
        except OSError:
            pass
    addrs = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in open(f).read().splitlines()[1:]:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in mine:
                addrs.append(cols[1].split(":")[0])
    return {"node_ip": ray.util.get_node_ip_address(), "listening": addrs}

got = []
cfg = types.SimpleNamespace(threads=1, gpus_per_job=0, retries=0)
ray_backend.run_jobs(listening, cfg, None, [os.getpid()], lambda j, r, e: got.append(r or e), None, 1)
print(json.dumps(got[0]))
"""


def case_ray_loopback(w: World, tmp: Path) -> None:
    """Item i: the private Ray instance of `tdsg bench --backend ray` (`run_jobs` without an
    address) listens on loopback only: a job run on it sees every listening socket of the bench's
    process tree on 127.0.0.1 (five listened on all interfaces); with --address the cluster's own
    settings are left alone."""
    import subprocess
    import sys

    pytest.importorskip("ray", reason="Ray is an optional dependency (make setup-cluster)")
    proc = subprocess.run([sys.executable, "-c", RAY_SOCKETS], cwd=REPO, capture_output=True, text=True,
                          timeout=240)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    loopback = {"0100007F", "0000000000000000FFFF00000100007F", "00000000000000000000000001000000"}
    assert seen["node_ip"] == "127.0.0.1", seen
    assert len(seen["listening"]) >= 3 and set(seen["listening"]) <= loopback, seen
    from tdsg_learning.experiments import ray_backend

    init, env = ray_backend.init_settings(None, 3)
    assert init == {"include_dashboard": False, "log_to_driver": False, "num_cpus": 3}
    assert env[ray_backend.SINGLE_HOST] == "0"
    init, env = ray_backend.init_settings("10.0.0.5:6379", 3)
    assert init["address"] == "10.0.0.5:6379" and "num_cpus" not in init
    assert ray_backend.SINGLE_HOST not in env


CASES: dict[str, Callable[[World, Path], None]] = {
    "a-shuffled-chunks-merged": case_shuffled_chunks,
    "a-lying-chunk-header-refused": case_lying_chunk_header,
    "b-file-errors-name-the-file": case_file_errors_name_the_file,
    "c-temp-files-swept": case_temps_swept,
    "c-fsync-before-replace": case_fsync_before_replace,
    "d-resume-checks-env-and-map": case_resume_checks_env,
    "e-actions-outside-bounds": case_actions_bounds,
    "f-chunk-size-capped": case_chunk_size_capped,
    "g-eval-per-env-file": case_eval_per_env_file,
    "h-map-notes-printed": case_map_notes_printed,
    "i-ray-private-on-loopback": case_ray_loopback,
    "j-progress-lines-in-logs": case_progress_lines,
}


@pytest.mark.parametrize("case", list(CASES))
def test_reliability_item(case: str, world: World, tmp_path: Path) -> None:
    CASES[case](world, tmp_path)
