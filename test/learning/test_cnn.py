"""Image encoders and random-crop augmentation (nn.cnn): the crop against a numpy reference, shapes of
both encoders, and GCBC on pixels learning a goal-directed action it can only read from the frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdsg_learning.nn.cnn import EncoderConfig, ImageActor, ImageEncoder, image_bc_loss, random_crop, to_float


def test_random_crop_equals_a_shifted_window_of_the_edge_padded_frame():
    x = torch.rand(5, 3, 9, 7)
    pad = 3
    out = random_crop(x, pad, torch.Generator().manual_seed(11))
    off = torch.randint(0, 2 * pad + 1, (5, 2), generator=torch.Generator().manual_seed(11)).numpy()
    padded = np.pad(x.numpy(), ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")
    for b in range(5):
        r, c = off[b]
        np.testing.assert_array_equal(out[b].numpy(), padded[b, :, r : r + 9, c : c + 7])
    assert not torch.equal(out, x)  # some sample moved (offset 3, 3 is the identity)
    assert torch.equal(random_crop(x, 0), x)


def test_to_float_and_both_encoders_shapes():
    frames = torch.randint(0, 256, (4, 64, 64, 3), dtype=torch.uint8)
    x = to_float(frames)
    assert x.shape == (4, 3, 64, 64) and x.dtype == torch.float32
    assert torch.allclose(x[1, 2, 5, 7], frames[1, 5, 7, 2].float() / 255)
    for kind in ("small", "impala"):
        enc = ImageEncoder(EncoderConfig(kind=kind, out_dim=32), 3, 64, 64)
        assert enc(x).shape == (4, 32)


@pytest.mark.parametrize(
    ("kwargs", "needle"), [({"kind": "resnet"}, "resnet"), ({"crop_pad": -1}, "crop_pad")]
)
def test_bad_encoder_settings(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        EncoderConfig(**kwargs)


def _squares(rng: np.random.Generator, n: int, size: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Frames with one bright 4x4 square at a random place, and the square's centre in [-1, 1]."""
    pos = rng.integers(0, size - 4, size=(n, 2))
    frames = np.zeros((n, size, size, 3), np.uint8)
    for k, (r, c) in enumerate(pos):
        frames[k, r : r + 4, c : c + 4] = 255
    return frames, (pos + 2) / size * 2 - 1


def test_gcbc_on_pixels_learns_the_direction_to_the_goal_frame(one_torch_thread):
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    frames, at = _squares(rng, 256)
    goals, goal_at = _squares(rng, 256)
    actions = np.clip(goal_at - at, -1, 1).astype(np.float32)  # what a goal-reaching expert would do
    f, g, a = torch.from_numpy(frames), torch.from_numpy(goals), torch.from_numpy(actions)
    actor = ImageActor(EncoderConfig(kind="small", out_dim=64, crop_pad=1), (24, 24, 3), (64,), 2)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    baseline = float((a - a.mean(0)).square().mean())  # the best action that ignores the frames
    for _ in range(300):
        idx = torch.randint(0, 256, (64,))
        loss, _ = image_bc_loss(actor, f[idx], g[idx], a[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    actor.eval()
    with torch.no_grad():
        mse = float((actor(f, g)[0] - a).square().mean())
    assert mse < 0.25 * baseline, (mse, baseline)
