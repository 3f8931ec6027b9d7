"""HIQL: hierarchical implicit Q-learning with latent states as actions (Park et al. 2023; OGBench hiql.py).

One goal-conditioned value V(s, g) = MLP([s, φ(s, g)]) (2-member ensemble over
a shared goal representation φ, target copy of both), trained as GCIVL:
action-free expectile regression, r = 0 at the goal / −1 elsewhere, the
asymmetry decided by the target ensemble's advantage. φ(s, g) = MLP([s, g])
→ rep_dim, rescaled to length √rep_dim.

High-level actor π^h(z | s, g), z in φ-space: AWR toward z* = φ(s, s_{t+k})
(k = subgoal_steps, capped at the goal when the goal is a later state of the
same trajectory, at the trajectory end for random goals), weight
exp(α_h·(V(s_{t+k}, g) − V(s, g))).
Low-level actor π^ℓ(a | s, φ(s, w)) toward the waypoint w = s_{t+k}:
AWR with weight exp(α_ℓ·(V(s′, w) − V(s, w))); φ gets no gradient from the
actor (low_actor_rep_grad = False, OGBench's default).
Acting: z = π^h mean, renormalised to length √rep_dim; a = π^ℓ mean.

Defaults = OGBench hiql.py + hyperparameters.sh for pointmaze: subgoal_steps 25,
rep_dim 10, α_h = α_ℓ = 3, expectile 0.7, γ = 0.99 (0.995 on giant mazes),
τ = 0.005, value goals 0.2 current / 0.5 geometric future / 0.3 random, actor
goals uniform future; stitch datasets: actor_p_trajectory = actor_p_random = 0.5
(passed by the bench configs, since a dataset file does not say it is "stitch").

Option `ego_low_level` (legged bodies, not in OGBench): the subgoal is the world xy offset of
s_{t+k} from s (metres) instead of φ(s, s_{t+k}), and the low actor reads the torso-frame features
of s and of that point (`nn.body_frame`), the view the ant's low levels need
(docs/results/antmaze-diagnosis). The value and φ are unchanged.

Camera observations (`encoder: small|impala`, issue 32; as OGBench's visual HIQL): φ encodes the
state and goal frames stacked on the channel axis, the value reads its own encoding of the state
frame beside φ, the high actor encodes [state frame, goal frame], the low actor its state frame
beside z; one random crop per sample for all of its frames (`nn.cnn.View`, `FrameEncoder`).
`proprio` (the ant) adds the state's features after x, y beside every state encoding.

Deviations: LayerNorm in the actor MLPs too (TDSG paper §7.2: the same layers
for every baseline); preset sizes and step counts. `subgoal_observation` is
None: HIQL's subgoal is a point of φ-space, not an observation.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.agents import _baseline as bl
from tdsg_learning.agents.base import BasePolicy, Stage
from tdsg_learning.agents.hiql_losses import (  # noqa: F401 (the losses are part of this module's API)
    XY,
    high_actor_loss,
    high_forward,
    low_actor_loss,
    low_forward,
    low_input,
    no_grad_values,
    subgoal_dim,
    value_loss,
)
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import body_frame, cnn
from tdsg_learning.nn.nets import MLP, GaussianHead
from tdsg_learning.training import presets, rundir, schedules

# The config field that holds each gradient stage's step count (calibrated budgets set it).
STEP_FIELDS = {"hiql": "steps"}
VALUE_METRIC = "v_mean"  # the logged value estimate whose end-of-run trend bench tables check
ACTORS = ("high_actor", "low_actor")  # the networks actor_ema averages

@dataclass
class Config:
    hidden: tuple[int, ...] = (512, 512, 512)  # every MLP (value, φ, both actors)
    batch_size: int = 1024  # transitions per step
    lr: float = 3e-4  # Adam, all networks
    steps: int = 1_000_000  # gradient steps (presets set fewer)
    discount: float = 0.99  # γ (0.995 on giant mazes; config_for applies it)
    target_tau: float = 0.005  # soft update of the value target (φ included)
    expectile: float = 0.7  # value expectile τ
    high_alpha: float = 3.0  # high-level AWR inverse temperature
    low_alpha: float = 3.0  # low-level AWR inverse temperature
    awr_max_weight: float = 100.0  # clip of exp(α·A)
    subgoal_steps: int = 25  # k: the waypoint is k steps ahead
    rep_dim: int = 10  # φ dimension
    low_actor_rep_grad: bool = False  # let the low actor's loss train φ too
    const_std: bool = True  # fixed unit std for both actors (OGBench const_std)
    value_p_current: float = 0.2  # value goals: the state itself
    value_p_trajectory: float = 0.5  # value goals: Geom(1 − γ) future state
    value_p_random: float = 0.3  # value goals: random dataset state
    actor_p_trajectory: float = 1.0  # high-level goals: later state of the trajectory (stitch: 0.5)
    actor_p_random: float = 0.0  # high-level goals: random state (stitch: 0.5)
    actor_geom_sample: bool = False  # trajectory goals uniform over the rest of the trajectory
    actor_layer_norm: bool = True  # LayerNorm in the actor MLPs (TDSG paper §7.2: every baseline's
    # layers alike); False: OGBench's actors, which have none (issue 29's architecture-parity switch)
    fast: bool = True  # compiled fused update (trainer.make_update); False: the eager reference path
    bf16_matmul: bool = True  # fast path: float32 matmuls on bf16 units, float32 accumulation
    obs_norm: bool = False  # networks read (s − mean) / std from dataset statistics (data.normalization)
    ego_low_level: bool = False  # legged bodies: subgoal = world xy offset, torso-frame low actor (docstring)
    # -- learner schedules (training.schedules, issue 27; each off by default) ---------------------------
    actor_ema: float = 0.0  # > 0: Polyak averages of both actors (rate 1 − actor_ema per step), deployed
    actor_ema_start: float = 0.0  # the averages begin this fraction of the way through training (0: step 0)
    lr_decay_last: float = 0.0  # > 0: the lr follows a cosine to lr_min over this last fraction of steps
    lr_min: float = 0.0  # where the cosine ends
    # -- camera observations (issue 32; nn.cnn, docs/cameras.md; the fields as agents/gcbc.py's) ----------
    encoder: str = "none"  # none: state vectors; small (CPUs) | impala (OGBench): every network reads frames
    encoder_dim: int = 256  # image features each encoder hands its MLP
    crop_pad: int = 4  # random-crop augmentation in training: frames shift by up to this many pixels; 0: off
    proprio: bool = False  # with an encoder: the state's features after x, y beside each state encoding
    image_shape: tuple[int, ...] = ()  # [H, W, C] of the frames; set by the trainer from the dataset

    def __post_init__(self) -> None:
        self.hidden = tuple(self.hidden)
        self.image_shape = tuple(self.image_shape)
        cnn.check_encoder_fields(self)
        if self.encoder != "none" and self.ego_low_level:
            raise ValueError("ego_low_level: not with an image encoder (it needs world xy offsets)")
        if self.ego_low_level and self.obs_norm:
            raise ValueError("ego_low_level and obs_norm exclude each other (the torso-frame features read "
                             "raw observations)")  # fmt: skip
        if abs(self.actor_p_trajectory + self.actor_p_random - 1.0) > 1e-6:
            raise ValueError(
                "actor_p_trajectory + actor_p_random must be 1 (HIQL has no current-state actor goals)"
            )


def config_for(preset: str, env: str, **overrides: Any) -> Config:
    # Camera runs: the ant keeps its proprioception; eager updates (compiled conv nets were slower).
    visual = overrides.get("encoder", "none") != "none"
    camera = {"proprio": presets.family(env) == "antmaze", "fast": False} if visual else {}
    return bl.resolve(Config, "hiql", preset, env, overrides, **camera)


class GoalRep(nn.Module):
    """φ(s, g) = MLP([s, g]) scaled to length √rep_dim."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...], rep_dim: int) -> None:
        super().__init__()
        self.net = MLP(2 * obs_dim, hidden, rep_dim)
        self.scale = math.sqrt(rep_dim)

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return length_normalize(self.net(torch.cat([s, g], -1)), self.scale)


def length_normalize(x: torch.Tensor, scale: float) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp(min=1e-6) * scale


class Value(nn.Module):
    """V(s, g) = MLP([s, φ(s, g)]), 2 members over one shared φ; returns [2, B]."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...], rep_dim: int) -> None:
        super().__init__()
        self.rep = GoalRep(obs_dim, hidden, rep_dim)
        self.v = MLP(obs_dim + rep_dim, hidden, 1, ensemble=2)

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self.from_rep(s, self.rep(s, g))

    def from_rep(self, s: torch.Tensor, rep: torch.Tensor) -> torch.Tensor:
        """V(s, g) from φ(s, g) already computed (`no_grad_values` shares one φ call)."""
        return self.v(torch.cat([s, rep], -1)).squeeze(-1)


class ImageValue(nn.Module):
    """The camera version of `Value`: V(s, g) = MLP([enc(s), φ(s, g)]), φ = MLP(enc([s, g])) scaled to
    length √rep_dim, on `cnn.View`s; returns [2, B]; `rep` is φ."""

    def __init__(self, cfg: Config, shape: tuple[int, int, int], proprio_dim: int) -> None:
        super().__init__()
        ecfg = cnn.encoder_config(cfg)
        self.rep_enc = cnn.FrameEncoder(ecfg, shape, 2)
        self.rep_net = MLP(self.rep_enc.out_dim, cfg.hidden, cfg.rep_dim)
        self.state = cnn.FrameEncoder(ecfg, shape, 1, proprio_dim)
        self.v = MLP(self.state.out_dim + cfg.rep_dim, cfg.hidden, 1, ensemble=2)
        self.scale = math.sqrt(cfg.rep_dim)

    def rep(self, s: cnn.View, g: cnn.View) -> torch.Tensor:
        return length_normalize(self.rep_net(self.rep_enc(s, g)), self.scale)

    def forward(self, s: cnn.View, g: cnn.View) -> torch.Tensor:
        return self.from_rep(s, self.rep(s, g))

    def from_rep(self, s: cnn.View, rep: torch.Tensor) -> torch.Tensor:
        return self.v(torch.cat([self.state(s), rep], -1)).squeeze(-1)


def _image_networks(cfg: Config, obs_dim: int, act_dim: int) -> tuple[nn.Module, nn.Module, nn.Module]:
    """(value, high actor, low actor) on camera frames."""
    shape, pdim, ecfg = cnn.frame_shape(cfg), cnn.proprio_dim(cfg, obs_dim), cnn.encoder_config(cfg)
    high = cnn.ImageHead(ecfg, shape, 2, pdim, 0, cfg.hidden, cfg.rep_dim)
    low = cnn.ImageHead(ecfg, shape, 1, pdim, cfg.rep_dim, cfg.hidden, act_dim)
    return ImageValue(cfg, shape, pdim), high, low


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    if cfg.ego_low_level:
        body_frame.check_body(obs_dim, "hiql ego_low_level")
    if cfg.encoder != "none":  # camera frames
        value, high, low = _image_networks(cfg, obs_dim, act_dim)
        stds = [high.head.log_std, low.head.log_std]
    else:
        value = Value(obs_dim, cfg.hidden, cfg.rep_dim)
        high = GaussianHead(2 * obs_dim, cfg.hidden, subgoal_dim(cfg), False, layer_norm=cfg.actor_layer_norm)
        low_in = obs_dim if cfg.ego_low_level else obs_dim + cfg.rep_dim  # body_frame: 26 + 3 = 29
        low = GaussianHead(low_in, cfg.hidden, act_dim, False, layer_norm=cfg.actor_layer_norm)
        stds = [high.log_std, low.log_std]
    if cfg.const_std:
        for log_std in stds:
            log_std.requires_grad_(False)
    nets: dict[str, nn.Module] = {
        "value": value,
        "value_target": bl.frozen(copy.deepcopy(value)),
        "high_actor": high,
        "low_actor": low,
    }
    schedules.add_averages(nets, ACTORS, cfg)  # "<actor>_ema" under actor_ema
    return nets


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    value, value_t, high, low = nets["value"], nets["value_target"], nets["high_actor"], nets["low_actor"]
    vmix = bl.goal_mix(cfg.value_p_current, cfg.value_p_trajectory, cfg.value_p_random, True)
    traj_only = bl.goal_mix(0.0, 1.0, 0.0, cfg.actor_geom_sample)
    obs, act = data.observations, data.actions
    k = cfg.subgoal_steps
    camera = cfg.encoder != "none"
    if camera:
        cnn.check_frames(cfg, data.image_shape, "hiql")

    def sample() -> dict[str, torch.Tensor]:
        n = cfg.batch_size
        idx = data.sample_indices(n)
        vg = data.sample_goals(idx, vmix, cfg.discount)
        reward, mask = bl.gc_reward(idx, vg)
        end = data.ends[idx]
        way = torch.minimum(idx + k, end)  # low-level waypoint s_{t+k}
        # High level: a trajectory goal (target s_{t+k} capped at the goal) or a random goal
        # (target s_{t+k} capped at the trajectory end), as OGBench's HGCDataset.
        traj_goal = data.sample_goals(idx, traj_only, cfg.discount)
        rand_goal = data.sample_random_states(n)
        pick_random = data._rand(n) < cfg.actor_p_random
        hg = torch.where(pick_random, rand_goal, traj_goal)
        ht = torch.where(pick_random, way, torch.minimum(idx + k, traj_goal))
        if camera:
            rows = dict(zip(IMAGE_KEYS, (idx, idx + 1, vg, way, hg, ht), strict=True))
            return bl.image_batch(cfg, data, rows, {"a": act[idx], "reward": reward, "mask": mask})
        return {
            "s": obs[idx],
            "a": act[idx],
            "s_next": obs[idx + 1],
            "vg": obs[vg],
            "reward": reward,
            "mask": mask,
            "w": obs[way],
            "hg": obs[hg],
            "ht": obs[ht],
        }

    def loss(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        b = bl.views(b, IMAGE_KEYS) if camera else b  # camera batches: a cnn.View per state key
        pre = no_grad_values(value, value_t, b, cfg)  # type: ignore[arg-type]
        lv, iv = value_loss(value, b, cfg, pre)  # type: ignore[arg-type]
        ll, il = low_actor_loss(value, low, b, cfg, pre)  # type: ignore[arg-type]
        lh, ih = high_actor_loss(value, high, b, cfg, pre)  # type: ignore[arg-type]
        return lv + ll + lh, {**iv, **il, **ih}

    update, opt = bl.updater(cfg, loss, [value, high, low], targets=[(value_t, value)])
    schedule = schedules.for_stage(cfg, cfg.steps, [opt], nets, ACTORS)
    return [Stage("hiql", cfg.steps, sample, update, optimizers={"adam": opt}, schedule=schedule)]


IMAGE_KEYS = ("s", "s_next", "vg", "w", "hg", "ht")  # the states of a batch, each a frame in camera runs


class Policy(BasePolicy):
    """subgoal(obs, goal) → z = π^h mean rescaled to length √rep_dim (ego: the xy offset as it is);
    act(obs, z) → π^ℓ mean."""

    method = "hiql"
    subgoal_frames = True  # a camera run's high level reads the state's frame

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        super().__init__(run_dir, record, device)
        cfg = Config(**record["config"])
        self.config = cfg
        nets = build_networks(cfg, self.obs_dim, self.act_dim)
        high, low = (schedules.deployed_actor(a, cfg) for a in ACTORS)  # the averages under actor_ema
        nets = {k: nets[k] for k in (high, low)}
        rundir.load_weights(self.run_dir / rundir.WEIGHTS, nets)
        self.high = nets[high].to(self.device).eval()
        self.low = nets[low].to(self.device).eval()
        self.cond_dim = subgoal_dim(cfg)  # a camera run too: z, not the goal frame
        self._scale = math.sqrt(cfg.rep_dim)

    @torch.inference_mode()
    def _subgoal(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        z = self.high.trunk(torch.cat([obs, goal], -1))
        return z if self.config.ego_low_level else length_normalize(z, self._scale)

    @torch.inference_mode()
    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.low.trunk(low_input(obs, cond, self.config)).clamp(-1.0, 1.0)

    def _view(self, obs: torch.Tensor, frames: torch.Tensor) -> cnn.View:
        return cnn.View(frames, cnn.proprio_of(obs, self.config.proprio))

    @torch.inference_mode()
    def _subgoal_image(self, obs: torch.Tensor, goal: torch.Tensor, goal_frames: torch.Tensor,
                       frames: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        if frames is None:
            raise ValueError("image: this hiql run's high level reads the state's camera frame too")
        z = self.high.trunk((self._view(obs, frames), cnn.View(goal_frames)))
        return length_normalize(z, self._scale)

    @torch.inference_mode()
    def _act_image(self, obs: torch.Tensor, cond: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return self.low.trunk((self._view(obs, frames),), cond).clamp(-1.0, 1.0)

    def _value(self) -> Any:
        """The goal-conditioned value network (loaded on first use: deployment never needs it)."""
        if getattr(self, "_value_net", None) is None:
            value = build_networks(self.config, self.obs_dim, self.act_dim)["value"]
            rundir.load_weights(self.run_dir / rundir.WEIGHTS, {"value": value})
            self._value_net = value.to(self.device).eval()
        return self._value_net

    def subgoal_conditioner(self) -> Any:
        """φ(s, w): the low level's conditioning for an explicit waypoint state w (OGBench's HIQL);
        ego_low_level: w's xy offset from s. None for camera runs (diagnosis reads state vectors)."""
        if self.image_shape is not None:
            return None
        if self.config.ego_low_level:
            return lambda s, w: w[:, :XY] - s[:, :XY]
        value, n = self._value(), self.normalize_tensor
        return lambda s, w: value.rep(n(s), n(w))

    def learned_distance(self) -> Any:
        if self.image_shape is not None:
            return None
        value, n = self._value(), self.normalize_tensor
        return lambda s, g: -value(n(s), n(g)).mean(0)
