"""A trained expert, loaded from its directory without pickle: `Expert.act(obs, direction)`.

The directory is what `expert.train.train` writes: `config.json` (kind "tdsg-expert", body, the
feature layout version, the SAC config) and `weights.safetensors`. The collector and the
evaluator both use this class; `check_body(env)` refuses an env of another body.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tdsg_learning.envs.registry import parse_name
from tdsg_learning.expert.features import FEATURE_DIM, FEATURES_VERSION, OBS_DIM, features, unit
from tdsg_learning.expert.sac import Actor, SACConfig
from tdsg_learning.nn.inference import NumpyMLP
from tdsg_learning.training import rundir

KIND = "tdsg-expert"


class Expert:
    """Deterministic actions (tanh of the policy mean) for [B, 29] observations and [B, 2] directions."""

    def __init__(self, path: str | Path, device: str = "cpu") -> None:
        self.path = Path(path)
        config = self.path / rundir.CONFIG
        if not config.exists():
            raise FileNotFoundError(f"{self.path}: not an expert directory (no {rundir.CONFIG})")
        record = rundir.read_json(config)
        if not isinstance(record, dict) or record.get("kind") != KIND:
            raise ValueError(
                f"{config}: not an expert's config (kind {record.get('kind')!r}, expected {KIND!r})"
            )
        if record.get("features") != FEATURES_VERSION:
            raise ValueError(
                f"{config}: feature layout {record.get('features')!r}, this code reads {FEATURES_VERSION!r}"
            )
        self.record = record
        self.body: str = record["body"]
        self.env_name: str = record["env"]
        self.device = torch.device(device)
        self.actor = Actor(FEATURE_DIM, int(record["act_dim"]), SACConfig(**record["sac"])).to(self.device)
        rundir.load_weights(self.path / rundir.WEIGHTS, {"actor": self.actor})
        self.actor.eval()
        self.act_dim = self.actor.act_dim
        # One observation per call (collection, evaluation) runs in numpy: ~5x less per step.
        self._np_trunk = NumpyMLP(self.actor.trunk) if self.device.type == "cpu" else None

    def weights_sha256(self) -> str:
        """The hash of weights.safetensors (what a bag records as the expert that walked)."""
        import hashlib

        return hashlib.sha256((self.path / rundir.WEIGHTS).read_bytes()).hexdigest()

    def check_body(self, env_name: str) -> None:
        """ValueError unless `env_name` simulates the body this expert was trained for."""
        body = parse_name(env_name)[0]
        if body != self.body:
            raise ValueError(
                f"{self.path}: an expert for the {self.body} ({self.env_name}), not for {env_name}"
            )

    @torch.no_grad()
    def act(self, obs: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Torques in [-1, 1]: [29] + [2] -> [8], or [B, 29] + [B, 2] -> [B, 8]; any direction length."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != OBS_DIM:
            raise ValueError(f"expert observation has {obs.shape[-1]} numbers, expected {OBS_DIM}")
        x = features(obs, unit(direction))
        if self._np_trunk is not None and obs.ndim == 1:
            y = self._np_trunk(np.asarray(x, dtype=np.float32)[None])[0, : self.act_dim]
            return np.tanh(y.astype(np.float64))
        mean, _ = self.actor(torch.as_tensor(x, device=self.device))
        return torch.tanh(mean).cpu().numpy().astype(np.float64)

    def act_toward(self, obs: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
        """Torques that walk toward a nearby target position (the direction from the torso's xy)."""
        obs = np.asarray(obs, dtype=np.float64)
        return self.act(obs, np.asarray(target_xy, dtype=np.float64) - obs[..., :2])


def load(path: str | Path, device: str = "cpu") -> Expert:
    return Expert(path, device)
