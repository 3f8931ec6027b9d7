"""The contract between the agents and everything that runs them (docs/INTERFACES.md, "Agents and trainer").

- `Stage`: one step of an agent's training recipe, run in order by `tdsg_learning.training.trainer`.
- `Batch`, `Info`, `LossFn`: what a stage's `sample()` returns, what its `update(batch)` returns and
  the loss an update minimises (defined with the gradient step in `training.updates`, which the
  training package may use without importing this package: see below).
- `BasePolicy`: the policy API, load a run directory and answer subgoal(obs, goal) and act(obs, cond).
  Every Policy takes one observation [obs_dim] or a batch [B, obs_dim] of numpy arrays and returns
  numpy float32 arrays of the matching shape. Agents subclass `BasePolicy` and implement the
  torch-level `_subgoal` and `_act` on [B, ·] float32 tensors (and optionally `_subgoal_observation`);
  an agent may also answer single observations in numpy (`single_numpy`, `_subgoal_one`/`_act_one`),
  the per-step path of the deployed nodes. What diagnosis asks (`subgoal_conditioner`,
  `learned_distance`) is answered here too, so no caller branches on a method's name.
- `Agent`: what a method module provides; `tdsg_learning.agents` (the registry) finds a module by
  its name, and the trainer is handed the module itself.

Dependencies point one way: this package imports `tdsg_learning.training` (presets, rundir, the
gradient step); the training package never imports this one (test/system/test_layout.py), so the
trainer reads a Stage and an Agent by their attributes, as described here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from tdsg_learning.data import normalization
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import rundir
from tdsg_learning.training.schedules import StageSchedule
from tdsg_learning.training.updates import Batch, Info, LossFn

__all__ = ["Agent", "BasePolicy", "Batch", "Info", "LossFn", "Stage", "TensorFn"]

# `what` names of the numpy boundary that are observations (normalised under obs_norm); "cond" is the
# low level's conditioning vector, already in network space (a flat method's cond is subgoal()'s goal).
OBSERVATION_INPUTS = ("obs", "goal")
TensorFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class Stage:
    """One step of an agent's training recipe."""

    name: str  # metrics prefix and progress-bar label, unique within the agent
    steps: int = 0  # gradient steps; 0 means a one-shot stage (`run`)
    sample: Callable[[], Batch] | None = None  # draws one batch on the training device
    update: Callable[[Batch], Info] | None = (
        None  # one gradient step; returns 0-d tensors (synced only when logged)
    )
    run: Callable[[], dict[str, Any]] | None = (
        None  # one-shot body; returns JSON-able results for stages.json
    )
    optimizers: dict[str, torch.optim.Optimizer] = field(default_factory=dict)  # checkpointed with the stage
    artifacts: Callable[[Path], None] | None = (
        None  # writes extra run-directory files when the stage completes
    )
    # A gradient stage's step-indexed learning-rate decay and actor averages
    # (training.schedules.StageSchedule, built by `schedules.for_stage`); None: constant lr, no averages.
    schedule: StageSchedule | None = None

    def __post_init__(self) -> None:
        if self.steps > 0 and (self.sample is None or self.update is None):
            raise ValueError(f"stage {self.name}: a gradient stage needs sample and update")
        if self.steps == 0 and self.run is None:
            raise ValueError(f"stage {self.name}: a one-shot stage needs run")


class BasePolicy:
    """Shape handling and attributes shared by every method's Policy."""

    method: str = ""
    # A camera run's subgoal() reads the state's frame too (hierarchical methods: the planner then
    # subscribes to the camera); False: the subgoal of a flat method, the goal frame itself.
    subgoal_frames: bool = False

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
        # Camera runs (a config with an image `encoder`, issue 32): the [H, W, C] of the uint8 frames the
        # networks read beside the state vector; None: a state run. Their calls take the frames
        # (`image=` of the state, `goal_image=` of the goal); a flat method's conditioning vector is
        # then the goal frame, flattened (`_subgoal_image`).
        cfg = record.get("config") or {}
        shape = cfg.get("image_shape") if cfg.get("encoder", "none") != "none" else None
        self.image_shape: tuple[int, ...] | None = tuple(int(v) for v in shape) if shape else None
        if self.image_shape is not None:  # a flat method's cond (a hierarchical one sets its own)
            self.cond_dim = int(np.prod(self.image_shape))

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

    def _frames(self, x: np.ndarray | None, what: str, batch: int) -> torch.Tensor:
        """Camera frames uint8 [H, W, C] or [B, H, W, C] as a [batch, H, W, C] tensor (one frame is
        repeated for a batch); ValueError naming `what` for a missing frame or another shape/dtype."""
        if x is None:
            shape = list(self.image_shape or ())
            raise ValueError(f"{what}: this {self.method} run reads uint8 camera frames {shape}: none given")
        a = np.asarray(x)
        if a.ndim == 3:
            a = a[None]
        if a.dtype != np.uint8 or tuple(a.shape[1:]) != self.image_shape or a.shape[0] not in (1, batch):
            raise ValueError(
                f"{what}: expected uint8 {list(self.image_shape or ())} or [{batch}, "
                f"{', '.join(map(str, self.image_shape or ()))}], got {a.dtype} {list(a.shape)}"
            )
        a = np.ascontiguousarray(a) if a.flags.writeable else a.copy()  # e.g. a decoded message's bytes
        t = torch.from_numpy(a).to(self.device)
        return t.expand(batch, *t.shape[1:]) if t.shape[0] != batch else t

    def _no_frames(self, *frames: np.ndarray | None) -> None:
        if any(f is not None for f in frames):
            raise ValueError(f"image: this {self.method} run was trained on state vectors, not camera frames")

    def subgoal(
        self, obs: np.ndarray, goal: np.ndarray, goal_image: np.ndarray | None = None,
        image: np.ndarray | None = None,
    ) -> np.ndarray:
        """The low level's conditioning vector for (obs, goal): [cond_dim] or [B, cond_dim]. A camera
        run also reads the goal's frame `goal_image` (uint8 [H, W, C] or [B, H, W, C]) and, for a
        hierarchical method, the state's frame `image` (a flat method's subgoal is the goal frame)."""
        if self.image_shape is not None:
            o, single = self._tensor(obs, self.obs_dim, "obs")
            g, single_g = self._tensor(goal, self.obs_dim, "goal")
            g = g.expand(o.shape[0], -1) if g.shape[0] == 1 else g
            gf = self._frames(goal_image, "goal_image", o.shape[0])
            f = None if image is None else self._frames(image, "image", o.shape[0])
            return self._numpy(self._subgoal_image(o, g, gf, f), single and single_g)
        self._no_frames(goal_image, image)
        if self.single_numpy and np.ndim(obs) == 1 and np.ndim(goal) == 1:
            return self._subgoal_one(self._row(obs, "obs"), self._row(goal, "goal"))[0]
        o, single = self._tensor(obs, self.obs_dim, "obs")
        g, single_g = self._tensor(goal, self.obs_dim, "goal")
        if g.shape[0] != o.shape[0]:
            if g.shape[0] != 1:
                raise ValueError(f"goal batch {g.shape[0]} does not match obs batch {o.shape[0]}")
            g = g.expand(o.shape[0], -1)
        return self._numpy(self._subgoal(o, g), single and single_g)

    def act(self, obs: np.ndarray, cond: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action in [-1, 1] for (obs, conditioning vector); a camera run also reads the
        state's frame `image` (uint8 [H, W, C] or [B, H, W, C])."""
        if self.image_shape is not None:
            o, single = self._tensor(obs, self.obs_dim, "obs")
            c, _ = self._tensor(cond, self.cond_dim, "cond")
            if c.shape[0] != o.shape[0]:
                raise ValueError(f"cond batch {c.shape[0]} does not match obs batch {o.shape[0]}")
            return self._numpy(self._act_image(o, c, self._frames(image, "image", o.shape[0])), single)
        self._no_frames(image)
        if self.single_numpy and np.ndim(obs) == 1 and np.ndim(cond) == 1:
            return self._act_one(self._row(obs, "obs"), self._row(cond, "cond", self.cond_dim))[0]
        o, single = self._tensor(obs, self.obs_dim, "obs")
        c, _ = self._tensor(cond, self.cond_dim, "cond")
        if c.shape[0] != o.shape[0]:
            raise ValueError(f"cond batch {c.shape[0]} does not match obs batch {o.shape[0]}")
        return self._numpy(self._act(o, c), single)

    def __call__(
        self, obs: np.ndarray, goal: np.ndarray, image: np.ndarray | None = None,
        goal_image: np.ndarray | None = None,
    ) -> np.ndarray:
        """act(obs, subgoal(obs, goal)); a camera run with the state's and the goal's frames."""
        if self.image_shape is not None:
            with torch.inference_mode():
                return self.act(obs, self.subgoal(obs, goal, goal_image, image), image)
        self._no_frames(image, goal_image)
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
        """The conditioning vector; by default a flat method's: the goal itself (cond_dim = obs_dim)."""
        return goal

    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _subgoal_observation(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor | None:
        return None

    def _subgoal_image(
        self, obs: torch.Tensor, goal: torch.Tensor, goal_frames: torch.Tensor,
        frames: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """A camera run's conditioning vector (frames: the state's, None when not given); by default a
        flat method's: the goal frame, flattened (float32 pixel values 0-255, cond_dim = H * W * C)."""
        return goal_frames.reshape(goal_frames.shape[0], -1).to(torch.float32)

    def _act_image(self, obs: torch.Tensor, cond: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """A camera run's action for obs [B, obs_dim], cond [B, cond_dim], uint8 frames [B, H, W, C]."""
        raise NotImplementedError(f"{self.method} has no camera-image policy")

    def _subgoal_one(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _act_one(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class Agent(Protocol):
    """A method module (`tdsg_learning/agents/<name>.py`): a module satisfies this by its top-level names.

    Optional module constants, read with their defaults where they are used: `TIME_SHARES`
    ({gradient stage: share of a time budget}; the trainer), `STEP_FIELDS` ({gradient stage: config
    field of its steps}; calibrated budgets), `VALUE_METRIC` (bench tables), `DEPLOYMENT_FIELDS`
    (config fields `tdsg eval --set` may change; the loader).
    """

    # A dataclass; every field typed (checked by training.config_check) and checked further by
    # its own __post_init__ (choices, cross-field rules).
    Config: type
    # `Policy.method` is the method's registered name, the one config.json records.
    Policy: type[BasePolicy]

    def config_for(self, preset: str, env: str, **overrides: Any) -> Any: ...

    def build_networks(self, config: Any, obs_dim: int, act_dim: int) -> dict[str, nn.Module]: ...

    def stages(self, config: Any, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]: ...
