"""The expert's input: the ant's proprioceptive state and the commanded direction in the torso frame.

From the env's 29-dim AntMaze observation (qpos 15 + qvel 14, `envs.env.ANT_FIELDS`) the expert
keeps everything but the position x, y (a walking skill must not depend on where it walks), and
expresses every world-frame vector in the torso's frame: the world's up axis (the tilt, without
the yaw), the linear velocity, and the commanded direction. The features are then the same for
every heading of the ant, so the network learns one gait per body-relative direction instead of
one per (heading, direction) pair, which is what makes a few hundred thousand SAC steps enough.
(OGBench's expert took the raw observation minus xy plus the world direction; same information.)

Layout (29): z, up_body (3), joint angles (8), linear velocity in the torso frame (3), angular
velocity (3, MuJoCo's free joint already gives it in the torso frame), joint rates (8),
direction in the torso frame (3).
"""

from __future__ import annotations

import numpy as np

OBS_DIM = 29  # the AntMaze observation this module reads
FEATURE_DIM = 29
FEATURES_VERSION = "ant-torso-frame-v1"  # recorded in an expert's config.json; loading checks it


def rotate_into_body(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World vectors v [B, 3] in the frames of unit quaternions q [B, 4] (w, x, y, z): R(q)ᵀ v."""
    w = q_wxyz[:, :1]
    u = -q_wxyz[:, 1:4]  # the conjugate's vector part rotates world -> body
    uv = np.sum(u * v, axis=1, keepdims=True)
    uu = np.sum(u * u, axis=1, keepdims=True)
    return 2.0 * uv * u + (w * w - uu) * v + 2.0 * w * np.cross(u, v)


def features(obs: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """[B, 29] observations and [B, 2] world directions (unit or not) -> [B, 29] float32 features.

    Single inputs ([29], [2]) give a single row ([29])."""
    obs = np.asarray(obs, dtype=np.float64)
    direction = np.asarray(direction, dtype=np.float64)
    single = obs.ndim == 1
    obs = obs.reshape(-1, OBS_DIM)
    direction = direction.reshape(-1, 2)
    if obs.shape[0] != direction.shape[0]:
        raise ValueError(f"{obs.shape[0]} observations but {direction.shape[0]} directions")
    b = obs.shape[0]
    q = obs[:, 3:7]
    zeros = np.zeros((b, 1))
    vectors = np.concatenate(
        [
            np.broadcast_to([0.0, 0.0, 1.0], (b, 3)),  # world up
            obs[:, 15:18],  # linear velocity (world)
            np.concatenate([direction, zeros], axis=1),  # commanded direction (world, horizontal)
        ]
    )
    body = rotate_into_body(np.concatenate([q, q, q]), vectors)
    up, vel, dirn = body[:b], body[b : 2 * b], body[2 * b :]
    out = np.concatenate([obs[:, 2:3], up, obs[:, 7:15], vel, obs[:, 18:21], obs[:, 21:29], dirn], axis=1)
    out = out.astype(np.float32)
    return out[0] if single else out


def unit(v: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """Rows of v scaled to length 1 (a zero row stays zero)."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)
