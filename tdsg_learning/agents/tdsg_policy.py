"""TDSG's deployed Policy (subgoal(obs, goal) → unit TD direction or, ego_subgoal, a subgoal state;
act → action) and the subgoal bank of ego_subgoal runs.

Part of the TDSG agent (`tdsg_learning.agents.tdsg`, which re-exports `Policy` and
`add_subgoal_bank`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdsg_learning.agents.base import BasePolicy
from tdsg_learning.agents.tdsg_config import SUBGOAL_BANK, Config, build_networks
from tdsg_learning.agents.tdsg_losses import nearest_rows
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import body_frame, cnn
from tdsg_learning.nn.inference import NumpyMLP
from tdsg_learning.nn.losses import UNIT_EPS, unit
from tdsg_learning.training import rundir


def _bank_rows(n: int, size: int) -> np.ndarray:
    """The bank's dataset rows: `size` of n drawn without replacement, seed 0 (a resumed run, or a bank
    added to an older run, draws the same rows)."""
    return np.sort(np.random.default_rng(0).choice(n, min(size, n), replace=False))


def write_subgoal_bank(run_dir: Path, data: GCDataset, size: int) -> None:
    """run_dir/subgoal_bank.npz: `size` dataset states with their ψ, the pool ego_pool="window" picks
    subgoal states from."""
    assert data.h is not None
    i = torch.as_tensor(_bank_rows(data.size, size), device=data.device)
    rundir.save_npz(run_dir / SUBGOAL_BANK, observations=data.raw_observations(i), h=data.h[i].cpu().numpy())


def add_subgoal_bank(run_dir: str | Path, observations: np.ndarray) -> Path:
    """Write the subgoal bank of an ego_subgoal run trained before runs wrote one, from the dataset's
    observations (the run's own dataset: the rows are the ones its training would have drawn)."""
    from tdsg_learning import agents

    pol = agents.load_policy(run_dir)
    if not isinstance(pol, Policy) or not pol.config.ego:
        raise ValueError(f"{run_dir}: a subgoal bank is for TDSG runs with low_inputs='ego_subgoal'")
    obs = np.asarray(observations, dtype=np.float32)[_bank_rows(len(observations), pol.config.subgoal_bank)]
    with torch.inference_mode():
        h = pol.psi(torch.as_tensor(obs, device=pol.device)).cpu().numpy()
    path = Path(run_dir) / SUBGOAL_BANK
    rundir.save_npz(path, observations=obs, h=h)
    return path


class Policy(BasePolicy):
    """A trained TDSG run: subgoal(obs, goal) → unit TD direction (Eq. 12/18, decoder mean), act → action."""

    method = "tdsg"
    subgoal_frames = True  # a camera run's ψ(s) reads the state's frame

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        super().__init__(run_dir, record, device)
        cfg = Config(**{"ego_pool": "anchors", **record["config"]})  # older runs: the pool they had
        self.config = cfg
        nets = build_networks(cfg, self.obs_dim, self.act_dim)
        # With actor_ema the averaged actors are the deployed ones.
        actors = ["high_actor_ema", "low_actor_ema"] if cfg.actor_ema > 0 else ["high_actor", "low_actor"]
        keep = ["psi", *actors] + (["vae"] if cfg.use_subgoal_vae else [])
        nets = {k: nets[k] for k in keep}
        rundir.load_weights(self.run_dir / rundir.WEIGHTS, nets)
        self.psi = nets["psi"].member(0).to(self.device).eval()  # type: ignore[union-attr]
        self.high_actor = nets[actors[0]].to(self.device).eval()
        self.low_actor = nets[actors[1]].to(self.device).eval()
        self.vae = nets["vae"].to(self.device).eval() if cfg.use_subgoal_vae else None
        self.cond_dim = self.obs_dim if cfg.ego else cfg.psi_dim  # ego: the subgoal observation
        path = self.run_dir / rundir.ANCHORS
        if path.exists():
            z = rundir.read_npz(path, ("observations", "h"))  # errors name the file
            self.anchor_observations = z["observations"].astype(np.float32)
            self._anchor_h = torch.as_tensor(z["h"], device=self.device)
        else:
            self.anchor_observations = None
            self._anchor_h = None
        self._bank: tuple[torch.Tensor, torch.Tensor] | None = None  # (observations, h), loaded on first use
        # (obs, goal, h_t, h_hat) of the last call: the planner asks for the direction and then for
        # the subgoal's observation on the same input, which would otherwise run every net twice.
        self._last: tuple[torch.Tensor, ...] | None = None
        if self.device.type == "cpu" and not cfg.ego and self.image_shape is None:
            self._init_single_numpy()

    def _init_single_numpy(self) -> None:
        """Numpy copies of the deployed nets for one observation per call (the nodes' path).

        The goal's share of every first layer that reads ψ(g) is cached per goal: a planner keeps
        one goal for a whole episode, so a step costs ψ(s) and the rest of each net."""
        d = self.config.psi_dim
        self._np_psi = NumpyMLP(self.psi)
        self._np_high = NumpyMLP(self.high_actor.trunk, split=(d, d))
        self._np_decoder = None
        if self.vae is not None:
            z_dim = self.vae.decoder.weights[0].shape[1] - 2 * d
            self._np_decoder = NumpyMLP(self.vae.decoder, split=(d, d, z_dim))
        self._np_low = NumpyMLP(self.low_actor.trunk)
        self._goal_key: bytes | None = None
        self._goal_parts: tuple[np.ndarray, np.ndarray | None] = (np.empty(0), None)
        self._goal_h = np.empty(0, dtype=np.float32)
        self.single_numpy = True

    def _subgoal_one(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        key = goal.tobytes()
        if key != self._goal_key:
            h_g = self._np_psi(goal)
            dec = self._np_decoder
            self._goal_parts = (self._np_high.partial(1, h_g), None if dec is None else dec.partial(1, h_g))
            self._goal_h = h_g
            self._goal_key = key
        high_g, dec_g = self._goal_parts
        h_t = self._np_psi(obs)
        cfg = self.config
        if cfg.direct_goal and float(np.linalg.norm(self._goal_h - h_t)) <= cfg.subgoal_distance:
            v = self._goal_h - h_t
            return v / max(float(np.sqrt(np.dot(v[0], v[0]))), UNIT_EPS)
        h_hat = self._np_high.first([self._np_high.partial(0, h_t), high_g])  # the mean, as _subgoal
        if self._np_decoder is not None:
            dec = self._np_decoder
            h_hat = dec.first([dec.partial(0, h_t), dec_g, dec.partial(2, h_hat)])
        v = h_hat - h_t
        return v / max(float(np.sqrt(np.dot(v[0], v[0]))), UNIT_EPS)  # = losses.unit

    def _act_one(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        return np.clip(self._np_low(np.concatenate([obs, cond], -1)), -1.0, 1.0)

    def _subgoal_h(
        self, obs: torch.Tensor, goal: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(h_t, h_hat, near): near marks rows whose goal is within d (direct_goal: h_hat = h_g there)."""
        last = self._last
        if (
            last is not None
            and last[0].shape == obs.shape
            and last[1].shape == goal.shape
            and torch.equal(last[0], obs)
            and torch.equal(last[1], goal)
        ):
            return last[2], last[3], last[4]
        n = obs.shape[0]
        hh = self.psi(torch.cat([obs, goal], 0))
        h_t, h_g = hh[:n], hh[n:]
        out = self.high_actor.trunk(torch.cat([h_t, h_g], -1))  # the deterministic mean
        h_hat = self.vae.decode(out, h_t, h_g) if self.vae is not None else out
        near = (h_g - h_t).norm(dim=-1, keepdim=True) <= self.config.subgoal_distance
        if self.config.direct_goal:
            h_hat = torch.where(near, h_g, h_hat)
        self._last = (obs.clone(), goal.clone(), h_t, h_hat, near)
        return h_t, h_hat, near

    @torch.inference_mode()
    def _subgoal(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        h_t, h_hat, near = self._subgoal_h(obs, goal)
        if self.config.ego:
            return self._ego_subgoal(goal, h_t, h_hat, near)
        return unit(h_hat - h_t)

    def _ego_subgoal(
        self, goal: torch.Tensor, h_t: torch.Tensor, h_hat: torch.Tensor, near: torch.Tensor
    ) -> torch.Tensor:
        """The subgoal state for the torso-frame low level (ego_pool), or the goal itself within d of
        it (direct_goal)."""
        if self.config.ego_pool == "window":
            w = self._window_subgoal(h_t, h_hat)
        else:
            if self._anchor_h is None or self.anchor_observations is None:
                path = self.run_dir / rundir.ANCHORS
                raise FileNotFoundError(f"{path}: low_inputs='ego_subgoal' needs the anchors")
            anchor_obs = torch.as_tensor(self.anchor_observations, device=self.device)
            w = anchor_obs[nearest_rows(h_hat, self._anchor_h)]
        if self.config.direct_goal:  # ψ(goal) is the one _subgoal_h computed: no second forward
            w = torch.where(near, goal, w)
        return w

    def _window_subgoal(self, h_t: torch.Tensor, h_hat: torch.Tensor) -> torch.Tensor:
        """Of the bank's states at TD distance (d − w, d + w) from h_t, the one nearest h_hat; rows
        with none in that window take the bank state nearest h_hat."""
        if self._bank is None:
            path = self.run_dir / SUBGOAL_BANK
            if not path.exists():
                raise FileNotFoundError(f"{path}: ego_pool='window' needs the run's subgoal bank "
                                        "(ego_subgoal runs write it with their anchors)")  # fmt: skip
            z = rundir.read_npz(path, ("observations", "h"))
            self._bank = (torch.as_tensor(z["observations"], device=self.device),
                          torch.as_tensor(z["h"], device=self.device))  # fmt: skip
        bank_obs, bank_h = self._bank
        cfg = self.config
        d_t = torch.cdist(h_t, bank_h)
        lo, hi = cfg.subgoal_distance - cfg.subgoal_window, cfg.subgoal_distance + cfg.subgoal_window
        inside = (d_t > lo) & (d_t < hi)
        d_hat = torch.cdist(h_hat, bank_h)
        k = torch.where(inside, d_hat, torch.inf).argmin(1)
        k = torch.where(inside.any(1), k, d_hat.argmin(1))
        return bank_obs[k]

    # -- camera runs: the states packed with their frames (nn.cnn.pack), then as for state vectors -------
    def _packed(self, obs: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return cnn.pack(frames, cnn.proprio_of(obs, self.config.proprio))

    @torch.inference_mode()
    def _subgoal_image(self, obs: torch.Tensor, goal: torch.Tensor, goal_frames: torch.Tensor,
                       frames: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        if frames is None:
            raise ValueError("image: this tdsg run's ψ reads the state's camera frame too")
        return self._subgoal(self._packed(obs, frames), self._packed(goal, goal_frames))

    @torch.inference_mode()
    def _act_image(self, obs: torch.Tensor, cond: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return self._act(self._packed(obs, frames), cond)

    @torch.inference_mode()
    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = body_frame.actor_input(obs, cond) if self.config.ego else torch.cat([obs, cond], -1)
        return self.low_actor.trunk(x).clamp(-1.0, 1.0)

    def subgoal_conditioner(self) -> Any:
        """unit(ψ(w) − ψ(s)): the direction Eq. 12/17 builds for an explicit subgoal state w; with
        low_inputs='ego_subgoal' the low level is conditioned on the subgoal state w itself."""
        if self.config.ego:
            return lambda s, w: w
        if self.image_shape is not None:  # diagnosis reads state vectors
            return None
        n = self.normalize_tensor
        return lambda s, w: unit(self.psi(n(w)) - self.psi(n(s)))

    def learned_distance(self) -> Any:
        if self.image_shape is not None:
            return None
        n = self.normalize_tensor
        return lambda s, g: (self.psi(n(s)) - self.psi(n(g))).norm(dim=-1)

    @torch.inference_mode()
    def _subgoal_observation(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor | None:
        if self._anchor_h is None or self.anchor_observations is None:
            return None
        if self.image_shape is not None:  # camera runs: the last subgoal() call's subgoal, if for these rows
            last = self._last
            if last is None or last[3].shape[0] != obs.shape[0]:
                return None
            h_hat = last[3]
            k = nearest_rows(h_hat, self._anchor_h)
            return torch.as_tensor(self.anchor_observations, device=self.device)[k]
        _, h_hat, _ = self._subgoal_h(obs, goal)
        k = nearest_rows(h_hat, self._anchor_h)
        return torch.as_tensor(self.anchor_observations, device=self.device)[k]
