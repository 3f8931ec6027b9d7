"""Egocentric (torso-frame) inputs for a legged body's goal-conditioned actor, in torch.

The ant's 29-dim observation (qpos 15 + qvel 14, `envs.env.ANT_FIELDS`) is world-frame: xy (±12 m
in a large maze), the torso quaternion with its yaw, the world linear velocity. A walking skill
does not depend on where the ant is or which way it faces, but an MLP on those inputs has to
learn that rotation from data, one gait per (heading, direction) pair. The project's SAC expert
only learned to walk on torso-frame features (`expert.features`); this module gives the learned
policies the same view:
  state (26): z, the world up axis in the torso frame (3), joint angles (8), the linear velocity
              in the torso frame (3), angular velocity (3, already torso-frame), joint rates (8);
  goal (3):   the goal's xy relative to the torso, rotated into the torso frame, scaled to
              unit length, and its distance in metres (capped at GOAL_RANGE).
"""

from __future__ import annotations

import torch

ANT_OBS_DIM = 29
STATE_DIM = 26
GOAL_DIM = 3
GOAL_RANGE = 8.0  # metres: two maze cells; beyond, only the direction matters to a low level


def rotate_into_body(q_wxyz: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """World vectors v [B, 3] in the frames of unit quaternions q [B, 4] (w, x, y, z): R(q)ᵀ v."""
    w = q_wxyz[:, :1]
    u = -q_wxyz[:, 1:4]  # the conjugate's vector part rotates world -> body
    uv = (u * v).sum(-1, keepdim=True)
    uu = (u * u).sum(-1, keepdim=True)
    return 2.0 * uv * u + (w * w - uu) * v + 2.0 * w * torch.linalg.cross(u, v)


def check_body(obs_dim: int, what: str) -> None:
    if obs_dim != ANT_OBS_DIM:
        raise ValueError(f"{what}: egocentric inputs read the ant's {ANT_OBS_DIM}-dim observation, "
                         f"got {obs_dim}")  # fmt: skip


def state_features(obs: torch.Tensor) -> torch.Tensor:
    """[B, 29] ant observations -> [B, 26] torso-frame features (module docstring)."""
    q = obs[:, 3:7] / obs[:, 3:7].norm(dim=-1, keepdim=True).clamp_min(1e-8)
    up = torch.zeros_like(obs[:, :3])
    up[:, 2] = 1.0
    body = rotate_into_body(torch.cat([q, q]), torch.cat([up, obs[:, 15:18]]))
    n = obs.shape[0]
    return torch.cat([obs[:, 2:3], body[:n], obs[:, 7:15], body[n:], obs[:, 18:21], obs[:, 21:29]], -1)


def goal_features(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """[B, 29] observations and goals -> [B, 3]: unit direction to the goal in the torso frame, distance."""
    q = obs[:, 3:7] / obs[:, 3:7].norm(dim=-1, keepdim=True).clamp_min(1e-8)
    d = torch.zeros_like(obs[:, :3])
    d[:, :2] = goal[:, :2] - obs[:, :2]
    body = rotate_into_body(q, d)[:, :2]
    dist = body.norm(dim=-1, keepdim=True)
    return torch.cat([body / dist.clamp_min(1e-6), dist.clamp_max(GOAL_RANGE)], -1)


def actor_input(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """[B, 29] observations and goal observations -> the egocentric actor input [B, 29]."""
    return torch.cat([state_features(obs), goal_features(obs, goal)], -1)
