"""The converter on hand-built bags: multi-rate sample-and-hold against a brute-force reference, bad input."""

from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tdsg_learning.data import dataset as ds
from tdsg_ros.bag import messages as M
from tdsg_ros.bag.collect import CollectConfig, collect
from tdsg_ros.bag.convert import ConvertError, convert
from tdsg_ros.bag.info import info
from tdsg_ros.bag.write import BagWriter

MS = 1_000_000


def _odom(t: int, x: float, vx: float) -> dict:
    return M.odometry(
        t, np.array([x, -x, 0.0]), np.array([0, 0, 0, 1.0]), np.array([vx, 2 * vx, 0.0]), np.zeros(3)
    )


def _multi_rate_bag(path: Path, rng: np.random.Generator) -> dict[str, list]:
    """/odom 50 Hz, /joint_states 20 Hz (with a 300 ms dropout), /cmd 25 Hz, one 2 s pause, one reset."""
    events: list[tuple[int, str, dict, np.ndarray]] = []
    t = 0
    for k in range(200):
        t = k * 20 * MS + (2000 * MS if k >= 120 else 0)  # the pause: a time gap
        x, vx = rng.normal(), rng.normal()
        events.append((t, "/odom", _odom(t, x, vx), np.array([x, -x, vx, 2 * vx])))
    for k in range(110):
        t = k * 50 * MS + 7 * MS
        t += 2000 * MS if t >= 2410 * MS else 0  # the command of the last odom before it stays
        if 600 * MS <= t < 900 * MS:
            continue  # dropout: odom rows here find a stale joint sample
        pos, vel = rng.normal(size=2), rng.normal(size=2)
        events.append(
            (t, "/joint_states", M.joint_states(t, ["j1", "j2"], pos, vel), np.concatenate([pos, vel]))
        )
    for k in range(175):
        t = k * 40 * MS + 3 * MS
        t += 2000 * MS if t >= 2410 * MS else 0  # the command of the last odom before it stays
        a = rng.uniform(-1, 1, size=2)
        events.append((t, "/cmd", M.multi_array(a, "command"), a))
    events.append((60 * 20 * MS + 1 * MS, "/tdsg/episode", M.episode(1), np.zeros(0)))
    events.sort(key=lambda e: e[0])
    specs = [
        M.TOPICS["/odom"],
        M.TOPICS["/joint_states"],
        M.TopicSpec("/cmd", "std_msgs/msg/Float64MultiArray"),
        M.TOPICS["/tdsg/episode"],
    ]
    with BagWriter(path, specs) as bag:
        for t, topic, content, _ in events:
            bag.write(topic, content, t)
    by_topic: dict[str, list] = {}
    for t, topic, _, value in events:
        by_topic.setdefault(topic, []).append((t, value))
    return by_topic


def _reference(ev: dict[str, list], staleness: int, gap: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Brute force over all messages, no streaming: what the converter must produce."""
    rows_o, rows_a, traj_id = [], [], []
    traj, last_t, new = 0, None, True
    resets = [t for t, _ in ev["/tdsg/episode"]]
    for t, odom in ev["/odom"]:
        if last_t is not None and (t - last_t > gap or any(last_t < r <= t for r in resets)):
            new = True
        last_t = t
        joints = [(tj, v) for tj, v in ev["/joint_states"] if tj <= t]
        cmds = [(tc, v) for tc, v in ev["/cmd"] if t <= tc]
        if not joints or t - joints[-1][0] > staleness:
            new = True
            continue
        if not cmds or cmds[0][0] - t > staleness:
            new = True
            continue
        if any(t < r <= cmds[0][0] for r in resets):  # a reset came before the command: unpaired
            new = True
            continue
        if new:
            traj += 1
            new = False
        rows_o.append(np.concatenate([odom, joints[-1][1]]))
        rows_a.append(cmds[0][1])
        traj_id.append(traj)
    return np.array(rows_o), np.array(rows_a), traj_id


MULTI_MAP = {
    "observation": [
        {
            "topic": "/odom",
            "type": "nav_msgs/msg/Odometry",
            "fields": [
                "pose.pose.position.x",
                "pose.pose.position.y",
                "twist.twist.linear.x",
                "twist.twist.linear.y",
            ],
        },
        {"topic": "/joint_states", "fields": ["position", "velocity"]},
    ],
    "action": {"topic": "/cmd", "fields": ["data"]},
    "episode": "/tdsg/episode",
    "gap": 0.5,
    "staleness": 0.1,
    "min_length": 1,
}


def test_multi_rate_bag_matches_brute_force_reference(tmp_path: Path) -> None:
    ev = _multi_rate_bag(tmp_path / "bag", np.random.default_rng(0))
    report = convert(tmp_path / "bag", tmp_path / "d.npz", MULTI_MAP)
    ref_o, ref_a, ref_traj = _reference(ev, 100 * MS, 500 * MS)
    d = ds.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(d.observations, ref_o.astype(np.float32))
    np.testing.assert_array_equal(d.actions, ref_a.astype(np.float32))
    ends = np.flatnonzero(np.diff(ref_traj)).tolist() + [len(ref_traj) - 1]
    assert np.flatnonzero(d.terminals).tolist() == ends
    assert report.splits["time gap"] == 1 and report.splits["episode"] == 1
    assert report.dropped["stale /joint_states"] > 0 and report.dropped["no command before episode end"] == 2
    assert report.rows + sum(report.dropped.values()) == len(ev["/odom"])
    assert d.metadata["observation_fields"][:2] == [
        "/odom:pose.pose.position.x",
        "/odom:pose.pose.position.y",
    ]
    assert len(d.metadata["observation_fields"]) == 8 and d.obs_dim == 8


def _small_bag(tmp_path: Path, name: str = "bag", steps: int = 300) -> Path:
    collect(CollectConfig(env="pointmaze-umaze", steps=steps, episode_steps=100, seed=0), tmp_path / name)
    return tmp_path / name


def _expect_error(bag: Path | str, out: Path, match: str, topic_map: dict | None = None, **kw) -> None:
    with pytest.raises(ConvertError, match=match):
        convert(bag, out, topic_map, **kw)
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]  # no temp file left


def test_bad_maps_name_topic_type_and_field(tmp_path: Path) -> None:
    bag = _small_bag(tmp_path)
    out = tmp_path / "out.npz"
    missing = {"observation": [{"topic": "/camera"}], "action": {"topic": "/tdsg/command"}}
    _expect_error(bag, out, r"topic /camera is not in the bag \(topics: .*/odom", missing)
    wrong_type = {
        "observation": [{"topic": "/tdsg/observation", "type": "nav_msgs/msg/Odometry"}],
        "action": {"topic": "/tdsg/command"},
    }
    _expect_error(
        bag,
        out,
        r"/tdsg/observation has type std_msgs/msg/Float64MultiArray, the map expects "
        r"nav_msgs/msg/Odometry",
        wrong_type,
    )
    bad_field = {
        "observation": [{"topic": "/odom", "fields": ["pose.pose.position.q"]}],
        "action": {"topic": "/tdsg/command"},
    }
    _expect_error(
        bag,
        out,
        r"field 'pose.pose.position.q' does not exist in nav_msgs/msg/Odometry "
        r"\(geometry_msgs/msg/Point has x, y, z\)",
        bad_field,
    )
    not_numeric = {
        "observation": [{"topic": "/odom", "fields": ["child_frame_id"]}],
        "action": {"topic": "/tdsg/command"},
    }
    _expect_error(bag, out, r"field 'child_frame_id' is string, not numeric", not_numeric)
    _expect_error(bag, out, r"unknown keys \['obs'\]", {"obs": [], "action": {"topic": "/x"}})
    _expect_error(tmp_path / "nope", out, r"bag .*nope does not exist")


def _corrupt_copy(src: Path, dst: Path, edit) -> Path:
    dst.mkdir()
    data = bytearray((src / f"{src.name}.mcap").read_bytes())
    (dst / f"{dst.name}.mcap").write_bytes(bytes(edit(data)))
    return dst


def test_truncated_and_corrupt_mcap(tmp_path: Path) -> None:
    bag = _small_bag(tmp_path, steps=3000)
    size = (bag / "bag.mcap").stat().st_size
    out = tmp_path / "out.npz"
    # Bad magic.
    bad = _corrupt_copy(bag, tmp_path / "magic", lambda b: b"GARBAGE!" + b[8:])
    _expect_error(bad, out, r"magic.mcap: not an MCAP file")

    # A damaged zstd frame in the second chunk: strict fails naming the chunk; the default skips
    # it and reports it (test_bag_crc.py covers damage that decompresses, caught by the CRC).
    def flip(b: bytearray) -> bytearray:
        second = b.find(b"\x28\xb5\x2f\xfd", b.find(b"\x28\xb5\x2f\xfd") + 4)
        b[second : second + 8] = bytes(x ^ 0xFF for x in b[second : second + 8])
        return b

    flipped = _corrupt_copy(bag, tmp_path / "flip", flip)
    _expect_error(
        flipped,
        out,
        r"flip.mcap \(chunk at byte \d+, log time [\d.]+\.\.[\d.]+ s\): chunk does not decompress",
        strict=True,
    )
    skipped = convert(flipped, tmp_path / "flip.npz")
    assert len(skipped.corrupt_chunks) == 1 and "chunk does not decompress" in skipped.corrupt_chunks[0]
    assert 0 < skipped.rows < 3000

    # Cut in the middle of the first chunk: nothing complete to read.
    cut = _corrupt_copy(bag, tmp_path / "cut", lambda b: b[:300])
    _expect_error(cut, out, r"topic /tdsg/observation is not in the bag")
    _expect_error(cut, out, r"cut.mcap: truncated at byte \d+", strict=True)
    # Cut mid-file, bare .mcap path: reads up to the last complete chunk.
    half = _corrupt_copy(bag, tmp_path / "half", lambda b: b[: size // 2])
    report = convert(half / "half.mcap", tmp_path / "half.npz")
    assert report.truncated and 0 < report.rows < 3000
    full = convert(bag, tmp_path / "full.npz")
    assert not full.truncated and full.rows == 3000
    a, b = ds.load(tmp_path / "half.npz"), ds.load(tmp_path / "full.npz")
    np.testing.assert_array_equal(a.observations, b.observations[: report.rows])


def test_empty_bag_nan_and_size_change(tmp_path: Path) -> None:
    out = tmp_path / "out.npz"
    with BagWriter(tmp_path / "empty", ["/tdsg/observation", "/tdsg/command"]):
        pass
    _expect_error(tmp_path / "empty", out, r"topic /tdsg/observation has no messages")

    def bag_with(path: Path, obs_at) -> None:
        with BagWriter(path, ["/tdsg/observation", "/tdsg/command"]) as w:
            for k in range(50):
                t = 5_000_000_000 + k * 10 * MS
                w.write("/tdsg/observation", M.observation(obs_at(k)), t)
                w.write("/tdsg/command", M.command(np.zeros(2)), t)

    bag_with(tmp_path / "nan", lambda k: [0.0, np.nan if k == 17 else 1.0, 0.0, 0.0])
    _expect_error(
        tmp_path / "nan",
        out,
        r"topic /tdsg/observation: NaN/Inf in data \(element 1\) at log time 5170000000 ns",
    )
    bag_with(tmp_path / "inf", lambda k: [np.inf if k == 3 else 0.0, 0.0])
    _expect_error(tmp_path / "inf", out, r"NaN/Inf in data \(element 0\) at log time 5030000000 ns")
    bag_with(tmp_path / "big", lambda k: [1e300 if k == 5 else 0.0, 0.0])
    _expect_error(
        tmp_path / "big", out, r"data element 0 = 1e\+300 overflows float32 at log time 5050000000 ns"
    )
    bag_with(tmp_path / "grow", lambda k: np.zeros(4 if k < 30 else 5))
    _expect_error(
        tmp_path / "grow",
        out,
        r"topic /tdsg/observation: observation size changed from 4 to 5 at log time 5300000000 ns",
    )


def test_cli_exit_codes_and_info(tmp_path: Path) -> None:
    bag = _small_bag(tmp_path)
    run = [sys.executable, "-m", "tdsg_ros.cli", "bag"]
    res = subprocess.run(
        [*run, "convert", str(bag), "--out", str(tmp_path / "d.npz"), "--no-progress"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert f"wrote {tmp_path / 'd.npz'}" in res.stdout and "300 rows in 3 trajectories" in res.stdout
    res = subprocess.run(
        [*run, "convert", str(tmp_path / "nobag"), "--out", str(tmp_path / "x.npz")],
        capture_output=True,
        text=True,
    )
    assert res.returncode != 0 and "does not exist" in res.stderr and not (tmp_path / "x.npz").exists()
    res = subprocess.run([*run, "info", str(bag), "--no-progress"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "/tdsg/observation" in res.stdout and "100.00 Hz" in res.stdout

    bi = info(bag)
    counts = {t.name: t.count for t in bi.topics}
    assert (
        counts["/tdsg/observation"] == counts["/tdsg/command"] == counts["/odom"] == counts["/clock"] == 300
    )
    assert counts["/tdsg/episode"] == 3
    assert bi.complete and bi.has_metadata and bi.message_count == sum(counts.values())
    assert bi.duration_s == pytest.approx(2.99)
    rates = {t.name: t.rate_hz for t in bi.topics}
    assert rates["/clock"] == pytest.approx(100.0)
    qos = {t.name: t.qos for t in bi.topics}
    assert "transient_local" in qos["/tdsg/episode"]


def test_per_message_compressed_bag(tmp_path: Path) -> None:
    """rosbag2's compression_mode: message (each CDR payload a zstd frame), written by rosbags itself."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    from tdsg_ros.bag.write import jazzy_typestore, qos_of

    ts = jazzy_typestore()
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(40, 4))
    writer = Writer(tmp_path / "zbag", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    with writer:
        conns = {
            t: writer.add_connection(
                t, M.TOPICS[t].msgtype, typestore=ts, offered_qos_profiles=[qos_of(M.TOPICS[t])]
            )
            for t in ("/tdsg/observation", "/tdsg/command")
        }
        for k in range(40):
            t = k * 10 * MS
            writer.write(
                conns["/tdsg/observation"],
                t,
                M.encode_cdr(M.TOPICS["/tdsg/observation"].msgtype, M.observation(obs[k])),
            )
            writer.write(
                conns["/tdsg/command"],
                t,
                M.encode_cdr(M.TOPICS["/tdsg/command"].msgtype, M.command(obs[k, :2])),
            )
    report = convert(tmp_path / "zbag", tmp_path / "z.npz")
    assert report.rows == 40
    np.testing.assert_array_equal(ds.load(tmp_path / "z.npz").observations, obs.astype(np.float32))


def test_corrupt_first_chunk_is_reported_as_corruption_not_as_a_missing_topic(tmp_path: Path) -> None:
    """Issue 33: 16 bytes flipped inside the first zstd chunk of a collected bag. That chunk held the
    schema and channel records, so the later (intact) chunks cannot be read either; convert must say
    which chunks are corrupt and why, and that the channel definitions went with them."""
    import shutil

    bag = _small_bag(tmp_path, steps=3000)  # 3 chunks
    bad = tmp_path / "bad"
    shutil.copytree(bag, bad)  # metadata.yaml included: it still lists every topic
    mcap = bad / "bag.mcap"
    data = bytearray(mcap.read_bytes())
    frame = data.find(b"\x28\xb5\x2f\xfd")  # the first zstd frame: inside the first chunk
    data[frame + 40 : frame + 56] = bytes(x ^ 0xFF for x in data[frame + 40 : frame + 56])
    mcap.write_bytes(bytes(data))
    out = tmp_path / "out.npz"
    for target in (bad, mcap):  # the bag directory, and the bare .mcap (no metadata.yaml)
        res = subprocess.run(
            [sys.executable, "-m", "tdsg_ros.cli", "bag", "convert", str(target), "--out", str(out),
             "--no-progress"],
            capture_output=True, text=True,
        )  # fmt: skip
        assert res.returncode == 2, res.stderr
        (line,) = res.stderr.strip().splitlines()  # one line, no traceback
        assert "topics: none" not in line and "is not in the bag" not in line
        assert "3 corrupt chunk(s)" in line
        first = r"chunk at byte 43, log time 0\.000000\.\.[\d.]+ s\): chunk does not decompress \(zstd"
        assert re.search(first, line)
        assert "channel definitions" in line and "lost with" in line
        # The later chunks are named as unreadable for that reason, not as damaged themselves.
        assert len(re.findall(r"message on undeclared channel \d+ \(declared in a corrupt chunk", line)) == 2
        assert not out.exists()


def test_namespace_found_in_every_kind_of_mcap(tmp_path: Path) -> None:
    """`namespace.bag_topics` reads the summary of a finished file, the channel records of a file cut
    before its summary, and (channels inside chunks, as rosbags writes them) every chunk."""
    from mcap.writer import CompressionType, Writer

    from tdsg_ros.bag.namespace import bag_topics, loop_namespaces

    topics = ["/robot3/tdsg/observation", "/robot3/tdsg/command", "/clock"]

    def write(path: Path, chunked: bool) -> Path:
        with path.open("wb") as f:
            w = Writer(f, use_chunking=chunked, compression=CompressionType.ZSTD)
            w.start("ros2", "test")
            sid = w.register_schema("std_msgs/msg/Float64MultiArray", "ros2msg", b"float64[] data")
            for k, topic in enumerate(topics):
                cid = w.register_channel(topic, "cdr", sid)
                w.add_message(cid, log_time=k, data=b"\x00\x01\x00\x00" + bytes(8), publish_time=k)
            w.finish()
        return path

    def cut(path: Path) -> Path:  # no summary, no footer, no data-end record: a killed writer's file
        raw = path.read_bytes()
        (summary_start,) = struct.unpack_from("<Q", raw, len(raw) - 8 - 29 + 9)
        path.write_bytes(raw[: summary_start - 13])
        return path

    for chunked in (False, True):
        whole = write(tmp_path / f"{chunked}.mcap", chunked)
        for f in (whole, cut(write(tmp_path / f"{chunked}-killed.mcap", chunked))):
            assert sorted(bag_topics([f])) == sorted(topics), f
            assert loop_namespaces(bag_topics([f])) == ["/robot3"]
    assert loop_namespaces(["/tdsg/observation", "/a/b/tdsg/observation", "/tdsg/command"]) == ["/", "/a/b"]
