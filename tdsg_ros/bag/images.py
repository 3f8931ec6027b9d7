"""Image observations for `tdsg bag convert`: sensor_msgs/Image and CompressedImage -> uint8 HWC frames.

An observation source whose topic carries `sensor_msgs/msg/Image` or `sensor_msgs/msg/CompressedImage`
is the dataset's image observation (at most one, never the primary source): it is held like any
secondary source (sample-and-hold within `staleness`), and its frames go to the dataset's
`images` array, uint8 [N, H, W, 3], beside the float state columns; no float copy of a frame is
ever made. `resize: [H, W]` in the source resizes every frame (bilinear, Pillow); without it all
frames must have one size.

How it rides through the pairer: the decoder stores each decoded frame in a `FrameStore` and
hands the pairer a one-number "vector", the frame's index, so the pairer's held-sample rules apply
to images unchanged. The index column travels as float32 (exact below 2**24 frames, checked) and
`take_images` replaces it by the frames after pairing.

Encodings: rgb8, bgr8, rgba8, bgra8 (alpha dropped), mono8 (grey to three channels); PNG or JPEG
in CompressedImage. Anything else is a ConvertError naming the bag, topic and encoding.
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_ros.bag.fields import ConvertError

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
MAX_FRAMES = 2**24  # frame indices ride in a float32 column: exact below this
_CHANNELS = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "rgba8": (4, (0, 1, 2)),
             "bgra8": (4, (2, 1, 0)), "mono8": (1, (0, 0, 0))}  # fmt: skip
_BLOCK = 4096  # frames copied per piece when gathering rows (bounded memory)


class FrameStore:
    """Decoded frames, uint8 [H, W, 3] each, appended to an anonymous temporary file on disk.

    Memory stays bounded however many frames a bag holds (1M 64x64 frames are 12 GB): the file is
    memory-mapped for `take`, and `np.savez` streams a mapped array out in 16 MiB pieces. The file
    has no name (`tempfile.TemporaryFile`), so nothing is left behind, even by a killed process.
    `directory`: where it lives (the dataset's directory: the space the dataset needs anyway)."""

    def __init__(self, directory: str | Path | None = None) -> None:
        self.directory = _existing(Path(directory)) if directory is not None else None
        self._file: Any = None
        self.count = 0
        self.shape: tuple[int, int, int] | None = None

    def add(self, frame: np.ndarray) -> int:
        if self.shape is None:
            self.shape = tuple(frame.shape)  # type: ignore[assignment]
            self._file = tempfile.TemporaryFile(dir=self.directory)
        self._file.write(np.ascontiguousarray(frame, dtype=np.uint8).tobytes())
        self.count += 1
        return self.count - 1

    def take(self, index: np.ndarray) -> np.ndarray:
        """Frames at `index` (int array), uint8 [len(index), H, W, 3], memory-mapped: the stored
        frames themselves when every frame is used once in order (the usual case), else a second
        anonymous file filled in blocks."""
        assert self.shape is not None and self._file is not None
        self._file.flush()
        stored = np.memmap(self._file, np.uint8, "r", shape=(self.count, *self.shape))
        if len(index) == self.count and np.array_equal(index, np.arange(self.count)):
            return stored
        out = np.memmap(
            tempfile.TemporaryFile(dir=self.directory), np.uint8, "w+", shape=(len(index), *self.shape)
        )
        for start in range(0, len(index), _BLOCK):
            out[start : start + _BLOCK] = stored[index[start : start + _BLOCK]]
        return out


def _existing(path: Path) -> Path:
    """`path` or its nearest ancestor that exists (the dataset's directory may not exist yet)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


class ImageDecoder:
    """CDR bytes of an Image/CompressedImage -> (frame index,) after storing the frame."""

    def __init__(
        self, store: Any, channel: Any, resize: list[int] | None, frames: FrameStore, bag: str
    ) -> None:
        self.topic = channel.topic
        self.msgtype = channel.msgtype
        self.store = store
        self.frames = frames
        self.resize = tuple(int(v) for v in resize) if resize else None
        self.where = f"{bag}: topic {channel.topic} ({channel.msgtype})"
        self.encoding: str | None = None
        if channel.message_encoding != "cdr":
            raise ConvertError(f"{self.where}: message encoding {channel.message_encoding!r}, expected cdr")

    def __call__(self, buf: Any) -> tuple[float, ...]:
        msg = self.store.deserialize_cdr(bytes(buf), self.msgtype)
        frame = self._raw(msg) if self.msgtype == IMAGE_TYPES[0] else self._compressed(msg)
        if self.resize is not None and frame.shape[:2] != self.resize:
            from PIL import Image

            h, w = self.resize
            frame = np.asarray(Image.fromarray(frame).resize((w, h), Image.BILINEAR), dtype=np.uint8)
        if self.frames.shape is not None and frame.shape != self.frames.shape:
            raise ConvertError(
                f"{self.where}: frame size changed from {self.frames.shape[:2]} to {frame.shape[:2]}; "
                "give the source 'resize: [H, W]'"
            )
        if self.frames.count >= MAX_FRAMES:
            raise ConvertError(f"{self.where}: more than {MAX_FRAMES} frames; split the bag")
        return (float(self.frames.add(frame)),)

    def _raw(self, msg: Any) -> np.ndarray:
        enc = str(msg.encoding)
        if enc not in _CHANNELS:
            raise ConvertError(f"{self.where}: encoding {enc!r} is not supported ({', '.join(_CHANNELS)})")
        self.encoding = self.encoding or enc
        c, order = _CHANNELS[enc]
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.asarray(msg.data, dtype=np.uint8)
        if h == 0 or w == 0 or step < w * c or data.size < step * h:
            raise ConvertError(f"{self.where}: {h}x{w} {enc} frame with step {step} and {data.size} bytes")
        pixels = data[: step * h].reshape(h, step)[:, : w * c].reshape(h, w, c)
        return np.ascontiguousarray(pixels[:, :, list(order)])

    def _compressed(self, msg: Any) -> np.ndarray:
        from PIL import Image

        fmt = str(msg.format).lower()
        if "png" not in fmt and "jpeg" not in fmt and "jpg" not in fmt:
            raise ConvertError(f"{self.where}: format {msg.format!r}: expected png or jpeg")
        self.encoding = self.encoding or fmt
        try:
            img = Image.open(io.BytesIO(bytes(np.asarray(msg.data, dtype=np.uint8))))
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
        except OSError as exc:
            raise ConvertError(f"{self.where}: a frame does not decode ({exc})") from None


def image_source(tm: Any, msgtypes: dict[str, str], bag: str) -> int | None:
    """Index of the image source among the map's observation sources (None: no image); refuses an
    image primary and a second image source."""
    found = [k for k, s in enumerate(tm.observation) if msgtypes.get(s.topic) in IMAGE_TYPES]
    if not found:
        return None
    if found[0] == 0:
        raise ConvertError(f"{bag}: observation[0] {tm.observation[0].topic} is an image; list a state "
                           "topic first (one row per message of the first source)")  # fmt: skip
    if len(found) > 1:
        raise ConvertError(
            f"{bag}: more than one image source ({', '.join(tm.observation[k].topic for k in found)})"
        )
    return found[0]


def take_images(
    obs: np.ndarray, dims: list[int], roles: dict, frames: FrameStore, tm: Any
) -> tuple[np.ndarray, np.ndarray | None, int | None, dict]:
    """(state columns without the frame-index column, uint8 frames of every row, the image source's
    index, the dataset metadata's `image` entry); (obs, None, None, {}) without an image source."""
    found = [(k, dec) for _, k, dec in roles.values() if isinstance(dec, ImageDecoder)]
    if not found:
        return obs, None, None, {}
    k, dec = found[0]
    column = sum(dims[:k])
    images = frames.take(obs[:, column].astype(np.int64))
    src = tm.observation[k]
    meta = {"topic": src.topic, "type": dec.msgtype, "encoding": dec.encoding,
            "shape": list(images.shape[1:]), "resize": src.resize}  # fmt: skip
    return np.delete(obs, column, axis=1), images, k, meta
