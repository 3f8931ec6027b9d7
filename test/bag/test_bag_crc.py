"""Chunk CRCs (issue 13): written by every writer path, verified by the reader, damage reported.

The damage case is the one that used to pass silently: a chunk whose zstd data still
decompresses, to different bytes (the observation (x, y) rewritten to (123, 456)). With its
CRC the reader skips that chunk and reports it by file, byte offset and log-time range
(`--strict`: exit 2); a bag whose chunks carry CRC 0 (written before this change) still reads.
"""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import zstandard
from cli_harness import error_line, run_cli

from tdsg_learning.data import dataset as ds
from tdsg_ros.bag import messages as M
from tdsg_ros.bag.collect import CollectConfig, collect
from tdsg_ros.bag.convert import convert
from tdsg_ros.bag.read import McapScanner, resolve
from tdsg_ros.bag.write import BagWriter

_REC = struct.Struct("<BQ")
_CHUNK = struct.Struct("<QQQI")


def chunks(mcap: Path) -> list[dict]:
    """Every Chunk record of the data section: offset, times, CRC and the decompressed records."""
    b = mcap.read_bytes()
    pos, out = 8, []
    while pos < len(b):
        op, length = _REC.unpack_from(b, pos)
        if op in (0x02, 0x0F):  # footer / data end
            break
        if op == 0x06:
            start, end, usize, crc = _CHUNK.unpack_from(b, pos + 9)
            (n,) = struct.unpack_from("<I", b, pos + 9 + 28)
            kind = b[pos + 9 + 32 : pos + 9 + 32 + n].decode()
            at = pos + 9 + 32 + n
            (clen,) = struct.unpack_from("<Q", b, at)
            data = b[at + 8 : at + 8 + clen]
            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize) if kind else data
            out.append({"offset": pos, "start": start, "end": end, "crc": crc, "kind": kind, "raw": raw,
                        "length": length})  # fmt: skip
        pos += 9 + length
    return out


def rewrite_chunk(src: Path, dst: Path, index: int, raw: bytes, crc: int | None = None) -> dict:
    """Copy `src` to `dst` with chunk `index` re-encoded from `raw`, keeping its stored CRC (or `crc`)."""
    b = src.read_bytes()
    c = chunks(src)[index]
    comp = zstandard.ZstdCompressor().compress(raw)
    body = _CHUNK.pack(c["start"], c["end"], len(raw), c["crc"] if crc is None else crc)
    body += struct.pack("<I", len(c["kind"])) + c["kind"].encode() + struct.pack("<Q", len(comp)) + comp
    dst.write_bytes(b[: c["offset"]] + _REC.pack(0x06, len(body)) + body + b[c["offset"] + 9 + c["length"] :])
    return c


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    """A `tdsg collect` bag of 3000 steps (several 1 MiB chunks) and the observations it recorded."""
    root = tmp_path_factory.mktemp("crc")
    seen: list[np.ndarray] = []
    cfg = CollectConfig(env="pointmaze-medium", steps=3000, episode_steps=1000, seed=4)
    collect(cfg, root / "bag", on_step=lambda e, o, a: seen.append(o.copy()))
    return root / "bag", seen


def test_every_chunk_has_its_crc_and_the_mcap_library_verifies_them(bag) -> None:
    from mcap.stream_reader import StreamReader

    path, _ = bag
    found = chunks(path / "bag.mcap")
    assert len(found) >= 3
    for c in found:
        assert c["crc"] != 0 and c["crc"] == zlib.crc32(c["raw"])
    with open(path / "bag.mcap", "rb") as f:  # the reference reader checks every CRC on the way
        kinds = [type(r).__name__ for r in StreamReader(f, validate_crcs=True).records]
    scanner = McapScanner(resolve(path).files)
    for _ in scanner.batches():
        pass
    assert kinds.count("Message") == sum(scanner.message_counts.values()) > 12000
    assert kinds[-1] == "Footer" and not scanner.state.corrupt


def _sample_bag(path: Path, fast: bool, rosbags_chunks: bool) -> None:
    with BagWriter(path, ["/clock", "/tdsg/observation", "/tdsg/command"], fast=fast) as w:
        assert w.crc
        if rosbags_chunks:  # rosbags' own close_chunk (CRC 0), as bags were written before issue 13
            del w._writer.storage.close_chunk
        rng = np.random.default_rng(0)
        for k in range(6000):
            t = k * 10_000_000
            w.write("/clock", M.clock(t), t)
            w.write("/tdsg/observation", M.observation(rng.normal(size=4)), t)
            w.write("/tdsg/command", M.command(rng.uniform(-1, 1, size=2)), t)


def test_crc_chunks_are_rosbags_bytes_but_the_crc_and_old_bags_still_read(tmp_path: Path) -> None:
    for fast in (True, False):
        new, old = tmp_path / f"new{fast}", tmp_path / f"old{fast}"
        _sample_bag(new / "bag", fast, rosbags_chunks=False)
        _sample_bag(old / "bag", fast, rosbags_chunks=True)
        a = bytearray((new / "bag" / "bag.mcap").read_bytes())
        b = (old / "bag" / "bag.mcap").read_bytes()
        crcs = chunks(new / "bag" / "bag.mcap")
        assert len(crcs) >= 2 and all(c["crc"] for c in crcs)
        assert all(c["crc"] == 0 for c in chunks(old / "bag" / "bag.mcap"))
        for c in crcs:  # zero the CRC field: then the files are equal byte for byte
            struct.pack_into("<I", a, c["offset"] + 9 + 24, 0)
        assert bytes(a) == b
        assert (new / "bag" / "metadata.yaml").read_bytes() == (old / "bag" / "metadata.yaml").read_bytes()
        r_new = convert(new / "bag", tmp_path / f"n{fast}.npz")
        r_old = convert(old / "bag", tmp_path / f"o{fast}.npz")
        assert r_new.rows == r_old.rows == 6000 and not r_old.corrupt_chunks
        np.testing.assert_array_equal(ds.load(tmp_path / f"n{fast}.npz").observations,
                                      ds.load(tmp_path / f"o{fast}.npz").observations)  # fmt: skip


def test_recorder_flush_closes_chunks_with_their_crc(tmp_path: Path) -> None:
    from tdsg_ros.nodes.recorder import close_pending_chunk

    with BagWriter(tmp_path / "bag", ["/tdsg/observation"]) as w:
        for k in range(3):
            w.write("/tdsg/observation", M.observation(np.full(4, float(k))), k)
            assert close_pending_chunk(w)  # what the recorder's flush timer does
    found = chunks(tmp_path / "bag" / "bag.mcap")
    assert len(found) == 3 and all(c["crc"] == zlib.crc32(c["raw"]) != 0 for c in found)


def test_damage_that_decompresses_is_caught_reported_and_skipped(bag, tmp_path: Path) -> None:
    path, seen = bag
    mcap = path / "bag.mcap"
    second = chunks(mcap)[1]
    # An observation well inside the second chunk (steps are 10 ms apart in sim time), as its CDR
    # float64 pair (x, y); its /tdsg/observation message comes first in the step, before /odom.
    k = second["start"] // 10_000_000 + 10
    xy = struct.pack("<dd", *seen[k][:2])
    assert xy in second["raw"]
    damaged_raw = second["raw"].replace(xy, struct.pack("<dd", 123.0, 456.0), 1)
    dmg = tmp_path / "damaged"
    dmg.mkdir()
    for name in ("metadata.yaml", "tdsg.json"):
        shutil.copy(path / name, dmg / name)
    rewrite_chunk(mcap, dmg / "bag.mcap", 1, damaged_raw)

    # The scanner: skipped and listed with file, offset and time range; strict raises.
    scanner = McapScanner(resolve(dmg).files)
    for _ in scanner.batches():
        pass
    (c,) = scanner.state.corrupt
    assert (c.file, c.offset, c.start_ns, c.end_ns) == (dmg / "bag.mcap", second["offset"], second["start"],
                                                         second["end"])  # fmt: skip
    assert c.reason.startswith("CRC-32 mismatch")
    where = rf"damaged/bag.mcap \(chunk at byte {second['offset']}, log time [\d.]+\.\.[\d.]+ s\)"

    info = run_cli("bag", "info", str(dmg), "--no-progress")
    assert info.returncode == 0, info.stderr
    assert "CORRUPT: 1 chunk(s) skipped" in info.stdout and f"chunk at byte {second['offset']}" in info.stdout
    error_line(run_cli("bag", "info", str(dmg), "--strict", "--no-progress"), 2, where + ": CRC-32 mismatch")

    out = tmp_path / "d.npz"
    error_line(run_cli("bag", "convert", str(dmg), "--out", str(out), "--strict", "--no-progress"), 2,
               where + ": CRC-32 mismatch")  # fmt: skip
    assert not out.exists()
    conv = run_cli("bag", "convert", str(dmg), "--out", str(out), "--no-progress")
    assert conv.returncode == 0, conv.stderr
    assert "1 corrupt chunk(s) skipped" in conv.stdout and f"chunk at byte {second['offset']}" in conv.stdout
    damaged, intact = ds.load(out), ds.load(convert(path, tmp_path / "intact.npz").out)
    assert not np.isin(damaged.observations, [123.0, 456.0]).any()  # the rewritten values never get in
    assert 0 < len(damaged) < len(intact)
    assert damaged.metadata["report"]["splits"].get("corrupt chunk skipped") == 1
    # Every row that survives is an intact row.
    rows = {r.tobytes() for r in intact.observations}
    assert all(r.tobytes() in rows for r in damaged.observations)

    # The same damage in a bag without CRCs (rosbags' CRC 0) is read unchecked, as before.
    old = tmp_path / "old"
    old.mkdir()
    rewrite_chunk(mcap, old / "bag.mcap", 1, damaged_raw, crc=0)
    unchecked = convert(old, tmp_path / "old.npz")
    assert not unchecked.corrupt_chunks and unchecked.rows == len(intact)
    assert np.isin(ds.load(tmp_path / "old.npz").observations, [123.0]).any()
