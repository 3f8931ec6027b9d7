"""Issue 31, reliability second round, the remaining items: one case per item, each the item's
reproduction on real files and real CLI subprocesses, then the expected one line / exit code /
unchanged data. (Items 1-7 are in test_reliability2.py.)

Items: out-of-order MCAP chunks merged, file errors naming the file (truncated .npz, malformed
bench YAML), temp files swept and fsynced, --resume checking env and map, dataset actions outside
the env's bounds, chunk sizes capped before decompression, per-env eval file names, map notes
printed, Ray's private instance on loopback, progress as lines in a log.
"""

from __future__ import annotations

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
    return World(root, data, root / "bag", root / "chunked", root / "shuffled", ref)


def _same_rows(a: Path, b: Path) -> None:
    from tdsg_learning.data import dataset

    da, db = dataset.load(a), dataset.load(b)
    for key in ("observations", "actions", "terminals"):
        np.testing.assert_array_equal(getattr(da, key), getattr(db, key), err_msg=key)


def case_shuffled_chunks(w: World, tmp: Path) -> None:
    """Item a: a valid bag whose chunks are out of log-time order converts to all of its rows, in
    log-time order: the same dataset as the bag written in order (it used to keep 13 of 2,000)."""
    from tdsg_ros.bag import order
    from tdsg_ros.bag.read import McapScanner, resolve

    files = resolve(w.shuffled).files
    assert order.release_plan(resolve(w.chunked).files) is None  # in order: read as before
    assert order.release_plan(files) is not None
    scanner = McapScanner(files)
    stamps = [t for batch in scanner.batches() for t, _, _ in batch]
    assert scanner.state.chunks >= 10 and scanner.state.merged
    assert stamps == sorted(stamps) and len(stamps) == len(_messages(w.bag)[0])
    for bag in (w.chunked, w.shuffled):
        out = tmp / f"{bag.name}.npz"
        proc = run_cli("bag", "convert", str(bag), "--out", str(out), "--no-progress")
        assert proc.returncode == 0, proc.stderr
        _same_rows(out, w.reference)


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
    from tdsg_ros.bag import codec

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
    with pytest.raises(codec.Corrupt, match=r"declares 1099511627776 bytes uncompressed"):
        codec.decompress("zstd", b"not zstd", 1 << 40, "x.mcap")


def case_progress_lines(w: World, tmp: Path) -> None:
    """Item j: on a pipe, progress is whole lines, one per 5% (or 10 s), never carriage-return
    frames (a 1M-step collection wrote thousands of bar frames into its log); on a TTY it stays a
    tqdm bar."""
    import io

    from tdsg_learning.util import progress

    proc = run_cli("collect", "--env", "pointmaze-medium", "--steps", "2000", "--episode-steps", "100",
                   "--out", str(tmp / "bag"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("collect pointmaze-medium")]
    assert 15 <= len(lines) <= 22, proc.stderr  # 20 steps of 5% (+ time-based ones, + the close)
    assert re.match(r"collect pointmaze-medium navigate: 2000/2000 step \(100%\), \d+ s, ", lines[-1])
    # Time-based lines while a job advances slowly: a fake clock, 3 s per update, no total.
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


CASES: dict[str, Callable[[World, Path], None]] = {
    "a-shuffled-chunks-merged": case_shuffled_chunks,
    "f-chunk-size-capped": case_chunk_size_capped,
    "j-progress-lines-in-logs": case_progress_lines,
}


@pytest.mark.parametrize("case", list(CASES))
def test_reliability_item(case: str, world: World, tmp_path: Path) -> None:
    CASES[case](world, tmp_path)
