"""The policy API (docs/INTERFACES.md): load a run directory, answer subgoal(obs, goal) and act(obs, cond).

`load(run_dir)` reads config.json, imports `tdsg_learning.agents.<method>` and
builds its `Policy` from the safetensors weights (no pickle anywhere).
Every Policy takes one observation [obs_dim] or a batch [B, obs_dim] of
numpy arrays and returns numpy float32 arrays of the matching shape.
Agents subclass `BasePolicy` and implement the torch-level `_subgoal` and
`_act` on [B, ·] float32 tensors (and optionally `_subgoal_observation`); an agent
may also answer single observations in numpy (`single_numpy`, `_subgoal_one`/`_act_one`),
the per-step path of the deployed nodes.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdsg_learning.data import normalization
from tdsg_learning.training import rundir

# `what` names of the numpy boundary that are observations (normalised under obs_norm); "cond" is the
# low level's conditioning vector, already in network space (a flat method's cond is subgoal()'s goal).
OBSERVATION_INPUTS = ("obs", "goal")
TensorFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class BasePolicy:
    """Shape handling and attributes shared by every method's Policy."""

    method: str = ""

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        self.run_dir = Path(run_dir)
        self.record = record
        self.device = torch.device(device)
        self.env_name: str = record["env"]
        self.obs_dim: int = int(record["obs_dim"])
        self.act_dim: int = int(record["act_dim"])
        self.observation_fields: list[str] = list(record["observation_fields"])
        self.cond_dim: int = self.obs_dim  # flat methods condition on the goal itself
        self.anchor_observations: np.ndarray | None = None
        # True when the method answers single observations through numpy (`nn/inference.py`),
        # as the deployed planner and controller call it: _subgoal_one/_act_one on [1, ·] rows.
        # Batched calls keep the torch path.
        self.single_numpy = False
        # obs_norm runs: observations and goals are normalised here, at the numpy boundary, before any
        # network sees them (data.normalization); None: the networks read raw observations.
        self.obs_stats = normalization.from_record(record, str(self.run_dir / rundir.CONFIG))

    # -- numpy boundary ----------------------------------------------------------------------------------
    def _tensor(self, x: np.ndarray, dim: int, what: str) -> tuple[torch.Tensor, bool]:
        a = np.ascontiguousarray(x, dtype=np.float32)  # views with negative strides are fine too
        single = a.ndim == 1
        if single:
            a = a[None]
        if a.ndim != 2 or a.shape[1] != dim:
            raise ValueError(f"{what}: expected shape [{dim}] or [B, {dim}], got {list(np.shape(x))}")
        if what in OBSERVATION_INPUTS and self.obs_stats is not None:
            a = self.obs_stats.normalize(a)
        return torch.from_numpy(a).to(self.device), single

    def _row(self, x: np.ndarray, what: str, dim: int | None = None) -> np.ndarray:
        """One observation-like vector as a [1, dim] float32 row (the single_numpy path's input)."""
        dim = self.obs_dim if dim is None else dim
        a = np.asarray(x, dtype=np.float32)
        if a.shape != (dim,):
            raise ValueError(f"{what}: expected shape [{dim}] or [B, {dim}], got {list(np.shape(x))}")
        if what in OBSERVATION_INPUTS and self.obs_stats is not None:
            a = self.obs_stats.normalize(a)
        return a.reshape(1, dim)

    def normalize_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """Observations as the networks read them (identity unless the run has obs_norm); for callers
        that feed a Policy's networks directly (diagnosis)."""
        return x if self.obs_stats is None else self.obs_stats.normalize_tensor(x)

    @staticmethod
    def _numpy(t: torch.Tensor, single: bool) -> np.ndarray:
        a = t.detach().to("cpu", torch.float32).numpy()
        return a[0] if single else a

    def subgoal(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The low level's conditioning vector for (obs, goal): [cond_dim] or [B, cond_dim]."""
        if self.single_numpy and np.ndim(obs) == 1 and np.ndim(goal) == 1:
            return self._subgoal_one(self._row(obs, "obs"), self._row(goal, "goal"))[0]
        o, single = self._tensor(obs, self.obs_dim, "obs")
        g, single_g = self._tensor(goal, self.obs_dim, "goal")
        if g.shape[0] != o.shape[0]:
            if g.shape[0] != 1:
                raise ValueError(f"goal batch {g.shape[0]} does not match obs batch {o.shape[0]}")
            g = g.expand(o.shape[0], -1)
        return self._numpy(self._subgoal(o, g), single and single_g)

    def act(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        """Deterministic action in [-1, 1] for (obs, conditioning vector)."""
        if self.single_numpy and np.ndim(obs) == 1 and np.ndim(cond) == 1:
            return self._act_one(self._row(obs, "obs"), self._row(cond, "cond", self.cond_dim))[0]
        o, single = self._tensor(obs, self.obs_dim, "obs")
        c, _ = self._tensor(cond, self.cond_dim, "cond")
        if c.shape[0] != o.shape[0]:
            raise ValueError(f"cond batch {c.shape[0]} does not match obs batch {o.shape[0]}")
        return self._numpy(self._act(o, c), single)

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        if self.single_numpy and np.ndim(obs) == 1 and np.ndim(goal) == 1:
            o = self._row(obs, "obs")
            return self._act_one(o, self._subgoal_one(o, self._row(goal, "goal")))[0]
        o, single = self._tensor(obs, self.obs_dim, "obs")
        g, _ = self._tensor(goal, self.obs_dim, "goal")
        if g.shape[0] != o.shape[0]:
            g = g.expand(o.shape[0], -1)
        with torch.inference_mode():
            return self._numpy(self._act(o, self._subgoal(o, g)), single)

    def subgoal_observation(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray | None:
        """An observation-space point showing the current subgoal (None if the method has none), in
        raw observation units (`_subgoal_observation` returns states read from the run's files)."""
        o, single = self._tensor(obs, self.obs_dim, "obs")
        g, _ = self._tensor(goal, self.obs_dim, "goal")
        if g.shape[0] != o.shape[0]:
            g = g.expand(o.shape[0], -1)
        out = self._subgoal_observation(o, g)
        return None if out is None else self._numpy(out, single)

    # -- what diagnosis asks (tdsg_learning.evaluation.diagnose); None: the method has no such part ---------
    def subgoal_conditioner(self) -> TensorFn | None:
        """cond(obs, subgoal_obs) on raw [B, obs_dim] tensors: the low level's conditioning vector for an
        explicit subgoal state, as its training built it (None: no separate low level)."""
        return None

    def learned_distance(self) -> TensorFn | None:
        """d(obs, goal) on raw [B, obs_dim] tensors, ≥ 0 and growing with the steps between them."""
        return None

    # -- per method ---------------------------------------------------------------------------------------
    def _subgoal(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _subgoal_observation(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor | None:
        return None

    def _subgoal_one(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _act_one(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        raise NotImplementedError


def load(run_dir: str | Path, device: str = "cpu", deploy: dict[str, Any] | None = None) -> BasePolicy:
    """Load the trained policy of a run directory (dispatches on config.json["method"]).

    `deploy` overrides config fields that only the policy reads (the method's DEPLOYMENT_FIELDS,
    e.g. TDSG's direct_goal); anything else is a ValueError naming the field."""
    from tdsg_learning.training import config_check

    run_dir = Path(run_dir)
    # Method, dims, fields and every config value checked first, so a bad file is one clear error.
    record = config_check.check_record(rundir.read_json(run_dir / rundir.CONFIG), run_dir / rundir.CONFIG)
    module = importlib.import_module(f"tdsg_learning.agents.{record['method']}")
    if deploy:
        allowed = getattr(module, "DEPLOYMENT_FIELDS", ())
        for key in deploy:
            if key not in allowed:
                can = ", ".join(allowed) if allowed else "none"
                raise ValueError(
                    f"--set {key}: not a deployment setting of {record['method']} (those: {can})"
                )
        values = config_check.check_overrides(module.Config, deploy, "--set")
        record = {**record, "config": {**record["config"], **values}}
    return module.Policy(run_dir, record, device=device)
