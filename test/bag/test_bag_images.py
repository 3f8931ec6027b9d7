"""Camera frames through real bags: `tdsg collect --camera` -> MCAP -> `tdsg bag convert` -> uint8 images
equal to an independent camera's renders of the recorded states; a user's bag with bgr8 Image and PNG
CompressedImage frames; resizing; bad image input refused naming the topic."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from tdsg_learning import envs
from tdsg_learning.data import dataset as ds
from tdsg_learning.envs.camera import Camera, CameraConfig
from tdsg_ros.bag import messages as M
from tdsg_ros.bag.collect import CollectConfig, collect
from tdsg_ros.bag.convert import ConvertError, convert
from tdsg_ros.bag.write import BagWriter

REPO = Path(__file__).resolve().parents[2]
CAMERA_MAP = REPO / "config" / "bag_map_camera.yaml"
MS = 1_000_000


def _camera_map(**image: object) -> dict:
    tm = yaml.safe_load(CAMERA_MAP.read_text())
    tm["observation"][1].update(image)
    return tm


def test_collected_frames_round_trip_as_uint8_images(tmp_path):
    seen: list[np.ndarray] = []
    cfg = CollectConfig(env="pointmaze-medium", steps=60, episode_steps=30, seed=3, camera=True)
    res = collect(cfg, tmp_path / "bag", on_step=lambda e, obs, a: seen.append(obs.copy()))
    assert res.steps == 60
    # The default map ignores the camera: the same rows, no images.
    plain = ds.load(convert(tmp_path / "bag", tmp_path / "plain.npz").out)
    assert plain.images is None
    rep = convert(tmp_path / "bag", tmp_path / "cam.npz", topic_map=yaml.safe_load(CAMERA_MAP.read_text()))
    data = ds.load(rep.out)
    assert data.images is not None and data.images.dtype == np.uint8 and data.images.shape == (60, 64, 64, 3)
    np.testing.assert_array_equal(data.observations, plain.observations)  # the state columns unchanged
    assert data.metadata["observation_fields"] == ["x", "y", "vx", "vy"]
    assert data.metadata["image"]["shape"] == [64, 64, 3] and data.metadata["image"]["encoding"] == "rgb8"
    # An independent camera on its own env renders each recorded state (the point: qpos = xy).
    env = envs.make("pointmaze-medium")
    env.reset(seed=0)
    cam = Camera(env, CameraConfig())
    for k, obs in enumerate(seen):
        np.testing.assert_array_equal(data.images[k], cam.render_qpos(obs[:2]), err_msg=f"row {k}")
    # Resized on request: uint8 at the asked size, the same picture (mean colour kept).
    small = ds.load(convert(tmp_path / "bag", tmp_path / "s.npz", topic_map=_camera_map(resize=[32, 16])).out)
    assert small.images.shape == (60, 32, 16, 3) and small.images.dtype == np.uint8
    diff = small.images.reshape(60, -1, 3).mean(1) - data.images.reshape(60, -1, 3).mean(1)
    assert np.abs(diff).max() < 6


def _user_bag(path: Path, frames: list[np.ndarray], encoding: str = "bgr8", png: bool = False) -> None:
    """/odom 20 Hz, a camera 20 Hz 5 ms after it, /cmd 20 Hz 8 ms after it: a robot's log."""
    from PIL import Image

    cam_type = "sensor_msgs/msg/CompressedImage" if png else "sensor_msgs/msg/Image"
    specs = [M.TOPICS["/odom"], M.TopicSpec("/cam", cam_type), M.TopicSpec("/cmd", "geometry_msgs/msg/Twist")]
    with BagWriter(path, specs) as bag:
        for k, f in enumerate(frames):
            t = k * 50 * MS
            bag.write("/odom", M.odometry(t, np.array([k, 0.0, 0]), np.array([0, 0, 0, 1.0]),
                                          np.zeros(3), np.zeros(3)), t)  # fmt: skip
            if png:
                buf = io.BytesIO()
                Image.fromarray(f).save(buf, format="PNG")
                msg = {"header": M.header(t, "cam"), "format": "png",
                       "data": np.frombuffer(buf.getvalue(), np.uint8)}  # fmt: skip
            else:
                msg = M.image(t, "cam", f[:, :, ::-1] if encoding == "bgr8" else f)
                msg["encoding"] = encoding
            bag.write("/cam", msg, t + 5 * MS)
            bag.write("/cmd", M.twist([0.1 * k, 0.0, 0.0]), t + 8 * MS)


def _user_map(cam_type: str) -> dict:
    return {
        "observation": [
            {"topic": "/odom", "fields": ["pose.pose.position.x"]},
            {"topic": "/cam", "type": cam_type},
        ],
        "action": {"topic": "/cmd", "fields": ["linear.x"]},
        "staleness": 0.02,
    }


@pytest.mark.parametrize("png", [False, True], ids=["bgr8-image", "png-compressed"])
def test_a_users_bag_pairs_each_row_with_its_frame(tmp_path, png):
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, size=(12, 20, 3), dtype=np.uint8) for _ in range(8)]
    _user_bag(tmp_path / "bag", frames, png=png)
    tm = _user_map("sensor_msgs/msg/CompressedImage" if png else "sensor_msgs/msg/Image")
    tm["staleness"] = 0.05
    rep = convert(tmp_path / "bag", tmp_path / "d.npz", topic_map=tm)
    data = ds.load(rep.out)
    # Row k (odom at 50k ms) holds the newest frame no older than 50 ms: frame k-1 (45 ms old);
    # row 0 has no frame yet and is dropped, as a secondary source's missing sample is.
    assert rep.dropped == {"missing /cam": 1}
    assert data.images.shape == (7, 12, 20, 3)
    np.testing.assert_array_equal(data.observations[:, 0], np.arange(1, 8))
    np.testing.assert_array_equal(data.images, np.stack(frames[:7]))  # bgr8 swapped back to rgb


@pytest.mark.parametrize(
    ("encoding", "needle"), [("16UC1", "encoding '16UC1'"), ("yuv422", "encoding 'yuv422'")]
)
def test_unsupported_encoding_names_the_topic(tmp_path, encoding, needle):
    frames = [np.zeros((4, 4, 3), np.uint8)] * 3
    _user_bag(tmp_path / "bag", frames, encoding=encoding)
    tm = _user_map("sensor_msgs/msg/Image")
    tm["staleness"] = 0.05
    with pytest.raises(ConvertError, match=rf"topic /cam .*{needle}"):
        convert(tmp_path / "bag", tmp_path / "d.npz", topic_map=tm)


def test_an_image_as_the_first_source_and_a_bad_resize_are_refused(tmp_path):
    _user_bag(tmp_path / "bag", [np.zeros((4, 4, 3), np.uint8)] * 3)
    tm = _user_map("sensor_msgs/msg/Image")
    tm["observation"].reverse()
    with pytest.raises(ConvertError, match=r"observation\[0\] /cam is an image"):
        convert(tmp_path / "bag", tmp_path / "d.npz", topic_map=tm)
    tm = _user_map("sensor_msgs/msg/Image")
    tm["observation"][1]["resize"] = [64]
    with pytest.raises(ConvertError, match="'resize' must be"):
        convert(tmp_path / "bag", tmp_path / "d.npz", topic_map=tm)


def test_cli_bad_image_is_one_line_exit_2(tmp_path):
    _user_bag(tmp_path / "bag", [np.zeros((4, 4, 3), np.uint8)] * 3, encoding="16UC1")
    tm = _user_map("sensor_msgs/msg/Image")
    tm["staleness"] = 0.05
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(tm))
    cmd = [sys.executable, "-P", "-m", "tdsg_ros.cli", "bag", "convert", str(tmp_path / "bag")]
    cmd += ["--no-progress"]
    cmd += ["--map", str(tmp_path / "map.yaml"), "--out", str(tmp_path / "d.npz")]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "/cam" in lines[0] and "16UC1" in lines[0], proc.stderr
    assert not (tmp_path / "d.npz").exists()


def test_images_load_memory_mapped_and_compressed_ones_in_memory(tmp_path):
    rng = np.random.default_rng(2)
    images = rng.integers(0, 256, size=(40, 8, 6, 3), dtype=np.uint8)
    data = ds.Dataset(rng.normal(size=(40, 4)), rng.normal(size=(40, 2)), np.zeros(40), {}, images)
    loaded = ds.load(ds.save(data, tmp_path / "d.npz"))
    assert isinstance(loaded.images, np.memmap) and not loaded.images.flags.writeable
    np.testing.assert_array_equal(loaded.images, images)
    # Another writer's compressed archive: the same arrays, read into memory.
    np.savez_compressed(tmp_path / "c.npz", observations=data.observations, actions=data.actions,
                        terminals=data.terminals, images=images)  # fmt: skip
    other = ds.load(tmp_path / "c.npz")
    assert not isinstance(other.images, np.memmap)
    np.testing.assert_array_equal(other.images, images)
    with pytest.raises(ValueError, match="images must be uint8"):
        short = ds.Dataset(data.observations, data.actions, data.terminals, {}, images[:39])
        ds.save(short, tmp_path / "x.npz")


@pytest.mark.parametrize(
    ("flags", "needle"),
    [(["--camera-size", "4"], "camera width 4"), (["--camera-view", "side"], "invalid choice")],
)
def test_collect_camera_flags_are_checked_before_anything_is_written(tmp_path, flags, needle):
    cmd = [sys.executable, "-P", "-m", "tdsg_ros.cli", "collect", "--camera", *flags, "--steps", "10"]
    cmd += ["--out", str(tmp_path / "bag"), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "bag").exists()
