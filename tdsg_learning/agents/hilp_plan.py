"""HILP-Plan: HILP with the authors' test-time midpoint planning in φ-space (Park et al. 2024, §5).

Training is HILP's (tdsg_learning/agents/hilp.py) plus a one-shot stage that
draws `planning_num_states` dataset states as waypoint candidates (saved to
planning.npz). Acting on (s, g): starting from φ_g = φ(g), repeat
`planning_num_recursions` times: among the candidates w, take the
`planning_num_knns` with the smallest max(‖φ(w) − φ(s)‖, ‖φ(w) − φ_g‖)
(states about halfway between s and the current target) and set φ_g to the
mean of their φ; then z = (φ_g − φ(s)) / ‖φ_g − φ(s)‖. Each recursion halves
the distance to the waypoint, so 3 recursions aim ~1/8 of the way to the goal.

Defaults = the authors' code: 3 recursions, 50 000 candidate states, 50
nearest. Deviation: the candidates are drawn once at training time with a
seeded generator (the authors sample them when evaluating), so a run
directory acts the same every time it is loaded.

Camera runs (`encoder: small|impala`): φ reads a state's frame, so planning.npz
also holds the candidates' frames, deflate-compressed (~1 KB a 64x64 frame,
~50 MB for 50 000), and the policy computes their φ when it loads.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tdsg_learning.agents import _baseline as bl
from tdsg_learning.agents import hilp
from tdsg_learning.agents.base import Stage
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn.losses import unit
from tdsg_learning.training import rundir

PLANNING = "planning.npz"


STEP_FIELDS = hilp.STEP_FIELDS  # the gradient stage is HILP's

@dataclass
class Config(hilp.Config):
    planning_num_recursions: int = 3  # midpoint refinements per step
    planning_num_states: int = 50_000  # waypoint candidates (dataset states)
    planning_num_knns: int = 50  # candidates averaged per refinement
    planning_seed: int = 0  # seed of the candidate draw



def config_for(preset: str, env: str, **overrides: Any) -> Config:
    return bl.resolve(Config, "hilp_plan", preset, env, overrides)


build_networks = hilp.build_networks


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    picked: dict[str, np.ndarray] = {}

    def run_pick() -> dict[str, Any]:
        # A numpy generator of its own: one-shot stages must not draw from the data generator.
        rng = np.random.default_rng(cfg.planning_seed)
        n = min(cfg.planning_num_states, data.size)
        picked["idx"] = np.sort(rng.choice(data.size, size=n, replace=False))
        return {"planning_states": int(n)}

    def save(run_dir: Path) -> None:
        idx = picked["idx"]
        arrays = {"indices": idx, "observations": data.raw_observations(idx)}
        if cfg.encoder != "none":  # sorted rows: one pass through the memory-mapped frames
            arrays["frames"] = np.asarray(data.images[idx])
        rundir.save_npz(run_dir / PLANNING, compressed=cfg.encoder != "none", **arrays)

    return [Stage("planning_states", run=run_pick, artifacts=save), *hilp.stages(cfg, data, nets)]


class Policy(hilp.Policy):
    """HILP's actor toward the planned φ-space waypoint; subgoal_observation = the nearest candidate state."""

    method = "hilp_plan"

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        record = dict(record)
        cfg = Config(**record["config"])
        record["config"] = {
            k: v for k, v in record["config"].items() if k in hilp.Config.__dataclass_fields__
        }
        super().__init__(run_dir, record, device)
        self.plan_config = cfg
        path = self.run_dir / PLANNING
        if not path.exists():
            raise FileNotFoundError(f"{path}: no planning states (was this run trained with hilp_plan?)")
        camera = self.image_shape is not None
        keys = ("observations", "frames") if camera else ("observations",)
        z = rundir.read_npz(path, keys)  # errors name the file
        n = len(z["observations"])
        if camera and z["frames"].shape != (n, *self.image_shape):
            got, want = list(z["frames"].shape), [n, *self.image_shape]
            raise ValueError(f"{path}: candidate frames {got}, expected {want}")
        self._ex_obs = torch.as_tensor(z["observations"], dtype=torch.float32, device=self.device)
        with torch.inference_mode():  # the file holds raw observations; phi reads normalised ones
            net_obs = self.normalize_tensor(self._ex_obs)
            if camera:
                frames = torch.from_numpy(z["frames"]).to(self.device)
                chunks = zip(net_obs.split(1024), frames.split(1024), strict=True)
                rows = [self._packed(o, f) for o, f in chunks]
            else:
                rows = list(net_obs.split(65536))
            self._ex_phi = torch.cat([self.phi(r) for r in rows], 0)
        self._last: tuple[int, torch.Tensor] | None = None  # rows and φ(waypoint) of the last plan

    def _plan(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = obs.shape[0]
        p = self.phi(torch.cat([obs, goal], 0))
        p_s, p_g = p[:n], p[n:]
        k = min(self.plan_config.planning_num_knns, self._ex_phi.shape[0])
        for _ in range(self.plan_config.planning_num_recursions):
            d = torch.maximum(torch.cdist(p_s, self._ex_phi), torch.cdist(p_g, self._ex_phi))
            near = d.topk(k, dim=-1, largest=False).indices
            p_g = self._ex_phi[near].mean(1)
        self._last = (n, p_g)
        return p_s, p_g

    @torch.inference_mode()
    def _subgoal(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        p_s, p_w = self._plan(obs, goal)
        return unit(p_w - p_s)

    @torch.inference_mode()
    def _subgoal_observation(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor | None:
        if self.image_shape is not None:  # φ needs frames: the waypoint of the last subgoal() call
            if self._last is None or self._last[0] != obs.shape[0]:
                return None
            p_w = self._last[1]
        else:
            _, p_w = self._plan(obs, goal)
        return self._ex_obs[torch.cdist(p_w, self._ex_phi).argmin(-1)]
