"""TDSG: Temporal Distance-aware Subgoal Generation (the paper's Alg. 3), one file.

Stages, in order:
  psi           ψ by Eq. 4 (ensemble, target network, goals 0.625 future / 0.375 random)
  precompute_h  h = ψ_0(s) for the whole dataset, on the training device
  subgoals      the TD-aware candidate table of Alg. 1 (or nothing: fixed-step fallback)
  vae           subgoal encoder/decoder, Eq. 6-7 (skipped when use_subgoal_vae is off)
  anchors       Alg. 2 on h via tdsg_learning.anchors.select, and each state's nearest anchor
  policies      high level (Eq. 8-10) and low level (Eq. 11, 13-16), updated together

Ablations (Table 3), each with its fallback:
  td_aware_sampling=False  → fixed-step subgoals s_{t+c}, c = fixed_subgoal_steps (HIQL's 25)
  use_anchors=False        → the sampled subgoal itself (all dataset states are candidates)
  use_subgoal_vae=False    → the high-level actor predicts h_sub directly in TD space
Direction strategies for the low-level actor (Table 4): "policy" (Eq. 12/18, default),
"dataset" (Eq. 17, the TD-aware sample), "uniform" (unit sphere).

Long module: one file per agent (the OGBench layout this package follows), so the whole method
reads top to bottom: its config (every field commented), one short loss function per equation,
the stages that compose them, and the deployed Policy.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tdsg_learning.agents.base import BasePolicy, Batch, Info, LossFn, Stage
from tdsg_learning.data.sampling import GCDataset, GoalMix, TDSubgoalSampler
from tdsg_learning.nn import body_frame
from tdsg_learning.nn.inference import NumpyMLP
from tdsg_learning.nn.losses import UNIT_EPS, awr_weights, expectile_loss, intrinsic_reward, unit
from tdsg_learning.nn.nets import MLP, GaussianHead, gaussian_log_prob, soft_update
from tdsg_learning.nn.td_repr import EXPECTILE_SIGNS, build_psi, ensemble_value_loss, precompute, psi_loss
from tdsg_learning.nn.vae import SubgoalVAE
from tdsg_learning.training import presets, rundir, updates

DIRECTIONS = ("policy", "dataset", "uniform")
LOW_INPUTS = ("direction", "ego_subgoal")
# Shares of a time budget (`tdsg train --minutes`) per gradient stage. From the cpu-steps preset's
# measured stage times at HIQL's budget (table1-quick's tdsg-equal-time row, the best TDSG there):
# ψ 60k steps ≈ 39%, VAE 10k ≈ 5%, policies 40k ≈ 56%; the VAE gets a little more room here.
TIME_SHARES = {"psi": 0.35, "vae": 0.10, "policies": 0.55}
# The config field that holds each gradient stage's step count (calibrated budgets set it).
STEP_FIELDS = {"psi": "psi_steps", "vae": "vae_steps", "policies": "rl_steps"}
VALUE_METRIC = "high_v"  # the logged value estimate whose end-of-run trend bench tables check
# Config fields only the Policy reads: `tdsg eval --set` may change them on a trained run.
DEPLOYMENT_FIELDS = ("direct_goal", "ego_pool")
EGO_POOLS = ("anchors", "window")
SUBGOAL_BANK = "subgoal_bank.npz"  # ego_subgoal runs: dataset states and their ψ (ego_pool="window")


@dataclass
class Config:
    # -- sizes (from the preset) ------------------------------------------------------------------
    hidden: tuple[int, ...] = (512, 512, 512)  # every MLP: Linear-GELU-LayerNorm blocks (§7.2)
    batch_size: int = 1024  # Table 5 (numeric)
    lr: float = 3e-4  # Adam, every network
    discount: float = 0.99  # γ for ψ, the high-level value and the low-level critics
    target_tau: float = 0.005  # soft target update coefficient (Table 5)
    compile: bool = False  # reference path only: wrap the losses (not the step) in torch.compile
    fast: bool = True  # compiled fused update (updates.make_update); False: the eager reference path
    bf16_matmul: bool = True  # fast path: float32 matmuls on bf16 units, float32 accumulation
    obs_norm: bool = False  # networks read (s − mean) / std from dataset statistics (data.normalization)
    # -- ψ: temporal distance representation (Eq. 3-4, §7.1) ----------------------------------------
    psi_steps: int = 200_000
    psi_dim: int = 32  # TD representation dimension (Table 5)
    psi_ensemble: int = 2  # ensemble members (authors' code); h uses member 0
    psi_expectile: float = 0.9  # τ_td
    psi_expectile_sign: str = "td_error"  # "td_error" (Eq. 4) | "target_advantage" (authors' code)
    psi_p_trajectory: float = 0.625  # geometric-future goals
    psi_p_random: float = 0.375  # uniformly random goals
    psi_target_tau: float | None = None  # ψ's own target rate; None: target_tau. 0.02 ranks distances
    # better at ~20k ψ steps but did not raise success (docs/results/psi-ablation), so not a default
    # -- TD-aware subgoal sampling (Alg. 1) ------------------------------------------------------------
    td_aware_sampling: bool = True  # False: fixed-step subgoals (ablation)
    subgoal_distance: float = 15.0  # d: target TD distance of a subgoal
    subgoal_window: float = 5.0  # the window is (d − w, d + w)
    subgoal_offsets: tuple[int, ...] | None = (
        None  # None: any later state (paper); e.g. (20,40,60,80,100): code
    )
    subgoal_max_offset: int | None = None  # look at most this many steps ahead (None: to the trajectory end)
    fixed_subgoal_steps: int = 25  # c for the fixed-step fallback
    # -- subgoal encoder/decoder (Eq. 6-7) --------------------------------------------------------------
    use_subgoal_vae: bool = True  # False: the high level predicts h_sub directly (ablation)
    vae_steps: int = 200_000
    z_dim: int = 10  # subgoal embedding dimension (Table 5)
    vae_beta: float = 0.1  # KL weight β
    vae_kappa: float = 0.8  # KL balancing κ (weight of the prior's term)
    # (the VAE's goals follow the high-level mix below: the decoder is queried on those goals)
    # -- anchors (Alg. 2) ---------------------------------------------------------------------------------
    use_anchors: bool = True  # False: the TD-aware subgoal itself is the target (ablation)
    anchor_delta: float = 20.0  # δ in TD units
    anchor_method: str = "tdsg"  # "tdsg" (Alg. 2) | "kmeans1x" | "kmeans2x" (§6.4 comparison)
    # -- high level (Eq. 8-10, §7.1) ------------------------------------------------------------------------
    rl_steps: int = 500_000  # joint high + low steps (Alg. 3)
    high_expectile: float = 0.7  # τ_high
    high_beta: float = 5.0  # β_high
    high_value_ensemble: int = 1  # "a single value function" (§7.2); 2 in the authors' code
    high_expectile_sign: str = "td_error"  # as psi_expectile_sign
    high_p_current: float = 0.2  # goal = the state itself
    high_p_trajectory: float = 0.5  # goal = a Geom(1 − γ) future state
    high_p_random: float = 0.3  # goal = a random dataset state
    awr_max_weight: float = 100.0  # clip of exp(β·A)
    high_cap_at_goal: bool = False  # a goal of the same trajectory nearer than the TD-aware subgoal is
    # the target itself (HIQL caps its subgoal index at the goal's); False: the paper, which aims past it
    # -- low level (Eq. 11, 13-16) ---------------------------------------------------------------------------
    low_expectile: float = 0.9  # τ_low
    low_beta: float = 10.0  # β_low
    low_q_ensemble: int = 2  # Q members; V regresses on their min (IQL)
    direction: str = "policy"  # actor's direction vector: "policy" | "dataset" | "uniform" (Table 4)
    direction_sample: bool = True  # "policy": z ~ π^h (Eq. 12); False: π^h's mean (authors' code)
    low_inputs: str = "direction"  # the low actor's conditioning: "direction" (Eq. 12-14: [s, unit TD
    # direction]) | "ego_subgoal" (legged bodies: torso-frame features of s and of a subgoal *state*,
    # nn.body_frame; trained on the TD-aware subgoal's observation with the advantage along its
    # direction, deployed on the nearest anchor's observation to π^h's subgoal). Critics unchanged.
    # -- low-level learning speed (issue 12; each off by default = the paper's recipe) -----------------
    low_hindsight: float = 0.0  # share of the actor's batch conditioned on unit(h_sub − h_t), its own
    # TD-aware subgoal sample (a state the data action leads toward: hindsight), instead of π^h's
    low_adv_norm: bool = False  # divide the low-level advantage by its batch std before exp(β·A)
    actor_ema: float = 0.0  # > 0: Polyak averages of both actors (rate 1 − actor_ema per step), used
    # by the Policy (evaluation and deployment) instead of the last weights
    # -- deployment -----------------------------------------------------------------------------------------
    direct_goal: bool = True  # ‖ψ(g) − ψ(s)‖ ≤ d: the low level heads for the goal itself (h_sub =
    # ψ(g)) instead of π^h's subgoal, which is trained to lie ~d away and misleads on goals nearer
    # than that. False: always the high level (the paper). Only the Policy reads it (DEPLOYMENT_FIELDS),
    # so `tdsg eval --set direct_goal=false` changes it on a trained run (docs/results/direct-goal)
    ego_pool: str = "window"  # ego_subgoal: where the deployed subgoal state comes from. "window": of the
    # run's subgoal bank, the state nearest π^h's subgoal among those whose TD distance from s lies in the
    # window (d − w, d + w) the low level was trained on. "anchors": the anchor nearest π^h's subgoal;
    # anchors lie δ apart, so it is often the one the body stands at (docs/results/antmaze-subgoal-pool).
    # Runs recorded before this field deploy "anchors", as they were evaluated.
    subgoal_bank: int = 16384  # ego_subgoal: random dataset states saved with the run for ego_pool="window"

    def __post_init__(self) -> None:
        self.hidden = tuple(self.hidden)
        if self.subgoal_offsets is not None:
            self.subgoal_offsets = tuple(self.subgoal_offsets)
        if self.direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {self.direction!r}")
        if self.anchor_method not in ("tdsg", "kmeans1x", "kmeans2x"):
            raise ValueError(f"anchor_method must be tdsg|kmeans1x|kmeans2x, got {self.anchor_method!r}")
        for name in ("psi_expectile_sign", "high_expectile_sign"):
            if getattr(self, name) not in EXPECTILE_SIGNS:
                raise ValueError(f"{name} must be one of {EXPECTILE_SIGNS}, got {getattr(self, name)!r}")
        if not 0.0 <= self.low_hindsight <= 1.0:
            raise ValueError(f"low_hindsight must be in [0, 1], got {self.low_hindsight!r}")
        if not 0.0 <= self.actor_ema < 1.0:
            raise ValueError(f"actor_ema must be in [0, 1), got {self.actor_ema!r}")
        if self.subgoal_window <= 0 or self.subgoal_distance - self.subgoal_window < 0:
            raise ValueError("need subgoal_window > 0 and subgoal_distance ≥ subgoal_window")
        if self.low_inputs not in LOW_INPUTS:
            raise ValueError(f"low_inputs must be one of {LOW_INPUTS}, got {self.low_inputs!r}")
        if self.ego_pool not in EGO_POOLS:
            raise ValueError(f"ego_pool must be one of {EGO_POOLS}, got {self.ego_pool!r}")
        if self.low_inputs == "ego_subgoal" and (self.obs_norm or not self.use_anchors):
            raise ValueError("low_inputs='ego_subgoal' needs raw observations (no obs_norm) and anchors "
                             "(its deployed subgoal is an anchor's observation)")  # fmt: skip

    @property
    def ego(self) -> bool:
        return self.low_inputs == "ego_subgoal"

    @property
    def psi_goals(self) -> GoalMix:
        return GoalMix(0.0, self.psi_p_trajectory, self.psi_p_random, geometric=True)

    @property
    def high_goals(self) -> GoalMix:
        return GoalMix(self.high_p_current, self.high_p_trajectory, self.high_p_random, geometric=True)


def config_for(preset: str, env: str, **overrides: Any) -> Config:
    """The resolved config for a preset and environment; keyword overrides replace fields."""
    sc = presets.scale(preset)
    hp = presets.env_hparams(env)
    cfg = Config(
        hidden=sc.hidden,
        batch_size=sc.batch_size,
        psi_steps=sc.psi_steps,
        vae_steps=sc.vae_steps,
        rl_steps=sc.rl_steps,
        psi_expectile=hp.tau_td,
        high_expectile=hp.tau_high,
        low_expectile=hp.tau_low,
        high_beta=hp.beta_high,
        low_beta=hp.beta_low,
        subgoal_distance=hp.subgoal_distance,
        anchor_delta=hp.anchor_delta,
        fast=sc.fast,
    )
    if preset in ("cpu", "cpu-steps", "demo"):
        # Looking 200 steps ahead covers the window (d + w = 20 TD units; measured ≈ 1.2 TD units
        # per env step on pointmaze, so ≈ 17 steps of straight motion) with room for detours;
        # scanning to the trajectory end (1000 offsets on 1M states) costs minutes on 2 cores.
        cfg = dataclasses.replace(cfg, subgoal_max_offset=200)
    if preset == "cpu":
        # The cpu recipe's low level: π^h's mean as the actor's direction and a softer AWR β_low = 3
        # (OGBench HIQL's α). docs/results/low-level-ablation, 12 CPU-minutes on medium-navigate:
        # suite / random 84 / 83% against the paper recipe's (sampled directions, β_low 10) 67 / 70%.
        # cpu-steps and demo keep the paper's recipe (the table1-quick and demo results used it).
        cfg = dataclasses.replace(cfg, direction_sample=False, low_beta=3.0)
    bad = set(overrides) - {f.name for f in dataclasses.fields(Config)}
    if bad:
        raise ValueError(f"unknown TDSG config field(s): {', '.join(sorted(bad))}")
    return dataclasses.replace(cfg, **overrides)


def gradient_stage_names(cfg: Config) -> list[str]:
    """The gradient stages `cfg` trains, in order (no VAE stage when the VAE is off)."""
    return ["psi", *(["vae"] if cfg.use_subgoal_vae else []), "policies"]


def _low_in_dim(cfg: Config, obs_dim: int) -> int:
    if cfg.ego:
        body_frame.check_body(obs_dim, "tdsg low_inputs='ego_subgoal'")
        return body_frame.STATE_DIM + body_frame.GOAL_DIM
    return obs_dim + cfg.psi_dim


def _high_out_dim(cfg: Config) -> int:
    return cfg.z_dim if cfg.use_subgoal_vae else cfg.psi_dim


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    """Every network of TDSG, by name (the names key weights.safetensors)."""
    d = cfg.psi_dim
    psi = build_psi(obs_dim, cfg.hidden, d, cfg.psi_ensemble)
    high_value = MLP(2 * d, cfg.hidden, 1, ensemble=cfg.high_value_ensemble)
    low_q = MLP(obs_dim + act_dim + d, cfg.hidden, 1, ensemble=cfg.low_q_ensemble)
    nets: dict[str, nn.Module] = {
        "psi": psi,
        "psi_target": copy.deepcopy(psi),
        "high_value": high_value,
        "high_value_target": copy.deepcopy(high_value),
        "high_actor": GaussianHead(2 * d, cfg.hidden, _high_out_dim(cfg), state_dependent_std=False),
        "low_q": low_q,
        "low_q_target": copy.deepcopy(low_q),
        "low_v": MLP(obs_dim + d, cfg.hidden, 1),
        "low_actor": GaussianHead(_low_in_dim(cfg, obs_dim), cfg.hidden, act_dim, state_dependent_std=False),
    }
    if cfg.use_subgoal_vae:
        nets["vae"] = SubgoalVAE(d, cfg.z_dim, cfg.hidden)
    if cfg.actor_ema > 0:
        nets["high_actor_ema"] = copy.deepcopy(nets["high_actor"])
        nets["low_actor_ema"] = copy.deepcopy(nets["low_actor"])
    for k in ("psi_target", "high_value_target", "low_q_target", "high_actor_ema", "low_actor_ema"):
        if k in nets:
            nets[k].requires_grad_(False)
    return nets


def _update(
    cfg: Config,
    loss_fn: LossFn,
    modules: list[nn.Module],
    targets: list[tuple[nn.Module, nn.Module]] | None = None,
    target_tau: float | None = None,
) -> tuple[Any, torch.optim.Adam]:
    """A stage's update (updates.make_update: fast or reference per cfg) and its Adam optimizer;
    `target_tau` replaces cfg.target_tau for this stage's targets."""
    opt = updates.adam(cfg.lr, *modules, fast=cfg.fast)
    update = updates.make_update(
        loss_fn,
        opt,
        targets or [],
        cfg.target_tau if target_tau is None else target_tau,
        fast=cfg.fast,
        bf16_matmul=cfg.bf16_matmul,
        compile_loss=cfg.compile,
    )
    return update, opt


class _State:
    """Data derived by the one-shot stages and read by later ones."""

    def __init__(self) -> None:
        self.sampler: TDSubgoalSampler | None = None
        self.nearest_anchor: torch.Tensor | None = None  # dataset index of each state's nearest anchor
        self.anchor_idx: torch.Tensor | None = None  # dataset indices of the anchors
        self.anchor_result: Any = None


def _subgoals(
    cfg: Config, data: GCDataset, st: _State, idx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Subgoal indices for states idx (TD-aware or fixed-step) and the in-window mask."""
    if cfg.td_aware_sampling:
        assert st.sampler is not None
        return st.sampler.sample(idx)
    return data.fixed_step_subgoals(idx, cfg.fixed_subgoal_steps), torch.ones_like(idx, dtype=torch.bool)


def cap_at_goal(
    data: GCDataset, idx: torch.Tensor, goal: torch.Tensor, sub: torch.Tensor, sub_a: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(sub, its target) with the goal in both wherever the goal is a state of idx's own trajectory
    that comes before the subgoal: the high level then learns to stop at a near goal."""
    before = (goal >= idx) & (goal <= data.ends[idx]) & (goal < sub)
    return torch.where(before, goal, sub), torch.where(before, goal, sub_a)


def nearest_rows(points: torch.Tensor, centres: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """For each row of `points`, the index of the nearest row of `centres` (Euclidean), chunked."""
    c2 = centres.square().sum(-1)
    out = []
    for i in range(0, points.shape[0], chunk):
        p = points[i : i + chunk]
        d = c2[None, :] - 2.0 * p @ centres.T  # ‖p‖² is constant per row
        out.append(d.argmin(-1))
    return torch.cat(out)


# -- losses: each a function of the networks and a batch, returning (loss, info) ----------------------
# Batches are the dicts drawn in `stages` (keys documented there); info values are 0-d tensors.


def psi_batch_loss(psi: MLP, psi_t: MLP, b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """ψ, Eq. 3-4 (td_repr.psi_loss) on a ψ batch (s, s_next, g, success)."""
    return psi_loss(
        psi,
        psi_t,
        b["s"],
        b["s_next"],
        b["g"],
        b["success"],
        cfg.discount,
        cfg.psi_expectile,
        cfg.psi_expectile_sign,
    )


def vae_batch_loss(vae: SubgoalVAE, b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """Subgoal encoder/decoder, Eq. 6-7, on a VAE batch (h_t, h_sub, h_g, eps, inside)."""
    loss, info = vae.loss(b["h_t"], b["h_sub"], b["h_g"], cfg.vae_beta, cfg.vae_kappa, eps=b["eps"])
    return loss, {**info, "subgoal_in_window": b["inside"].float().mean()}


def high_value_loss(v: torch.Tensor, hv_t: MLP, b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """High-level value, Eq. 10: V(h_t, h_g) (`v` [E, B], the online ensemble) regresses with the
    expectile τ_high on r + γ·mask·V̄(h_{t+1}, h_g); the reward is on environment states (the goal
    is the state itself: r = 0, mask = 0)."""
    h_g = b["h_g"]
    with torch.no_grad():
        if cfg.high_expectile_sign == "target_advantage":
            n = h_g.shape[0]
            rows = [torch.cat([b["h_next"], h_g], -1), torch.cat([b["h_t"], h_g], -1)]
            both = hv_t(torch.cat(rows, 0)).squeeze(-1)
            nv_t, v_t = both[:, :n], both[:, n:]
        else:  # V̄(h_t, h_g) is only needed by the code's sign variant
            nv_t = v_t = hv_t(torch.cat([b["h_next"], h_g], -1)).squeeze(-1)
    success = b["success"]
    loss = ensemble_value_loss(
        v,
        nv_t,
        v_t,
        success - 1.0,
        1.0 - success,
        cfg.discount,
        cfg.high_expectile,
        cfg.high_expectile_sign,
    )
    return loss, {"high_value_loss": loss.detach(), "high_v": v.detach().mean()}


def high_actor_loss(
    actor_out: tuple[torch.Tensor, torch.Tensor],
    v: torch.Tensor,
    hv: MLP,
    vae: SubgoalVAE | None,
    b: Batch,
    cfg: Config,
) -> tuple[torch.Tensor, Info]:
    """High-level actor, Eq. 8-9: AWR of π^h (`actor_out` = its (mean, log_std) at (h_t, h_g))
    toward the posterior mean z of the nearest anchor of the TD-aware subgoal (the anchor's h when
    the VAE is off), weight exp(β_high·A), A = V(h_anchor, h_g) − V(h_t, h_g) (`v`, online)."""
    h_t, h_g, h_a = b["h_t"], b["h_g"], b["h_sub_a"]
    mean, log_std = actor_out
    with torch.no_grad():
        adv = hv(torch.cat([h_a, h_g], -1)).squeeze(-1).mean(0) - v.detach().mean(0)
        w = awr_weights(adv, cfg.high_beta, cfg.awr_max_weight)
        target = vae.encode(h_t, h_a, h_g)[0] if vae is not None else h_a
    loss = -(w * gaussian_log_prob(target, mean, log_std)).mean()
    return loss, {"high_actor_loss": loss.detach(), "high_adv": adv.mean()}


@torch.no_grad()
def low_directions(
    actor_out: tuple[torch.Tensor, torch.Tensor], vae: SubgoalVAE | None, b: Batch, cfg: Config
) -> tuple[torch.Tensor, torch.Tensor]:
    """(the low-level actor's direction, the critics' direction), unit vectors in TD space.

    Actor, by the strategy of Table 4: "policy" decodes a sample (Eq. 12) or the mean (Eq. 18) of
    π^h; "dataset" points at the TD-aware subgoal (Eq. 17); "uniform" is random. Critics: toward
    a random dataset state (§7.1)."""
    h_t = b["h_t"]
    if cfg.direction == "policy":
        mean, log_std = actor_out[0].detach(), actor_out[1].detach()
        z = mean + torch.exp(log_std) * b["eps"] if cfg.direction_sample else mean
        h_hat = vae.decode(z, h_t, b["h_g"]) if vae is not None else z
        dir_actor = unit(h_hat - h_t)
    elif cfg.direction == "dataset":
        dir_actor = unit(b["h_sub"] - h_t)
    else:
        dir_actor = b["dir_uniform"]
    if cfg.ego:  # the actor is conditioned on the subgoal state itself: its advantage is along it
        dir_actor = unit(b["h_sub"] - h_t)
    if cfg.low_hindsight > 0:  # toward the state the data action leads to (its own subgoal)
        dir_actor = torch.where(b["hindsight"], unit(b["h_sub"] - h_t), dir_actor)
    return dir_actor, unit(b["h_rand"] - h_t)


@torch.no_grad()
def low_targets(
    lq_t: MLP, lv: MLP, b: Batch, dir_actor: torch.Tensor, dir_critic: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Every no-gradient value the low level needs, in one call of the target Q and one of V:
    min_i Q̄_i(s, a, ·) and V at the critics' direction (Q/V targets) and at the actor's (its
    advantage), and the intrinsic reward along the critics' direction (Eq. 11)."""
    s, a = b["s"], b["a"]
    n = s.shape[0]
    q = lq_t(torch.cat([torch.cat([s, a, dir_critic], -1), torch.cat([s, a, dir_actor], -1)], 0))
    q = q.squeeze(-1).min(0).values
    v = lv(torch.cat([torch.cat([b["s_next"], dir_critic], -1), torch.cat([s, dir_actor], -1)], 0))
    v = v.squeeze(-1)
    return {
        "reward": intrinsic_reward(b["h_t"], b["h_next"], dir_critic),
        "q_critic": q[:n],
        "q_actor": q[n:],
        "v_next": v[:n],
        "v_actor": v[n:],
    }


def low_critic_loss(
    lq: MLP, lv: MLP, b: Batch, dir_critic: torch.Tensor, tg: dict[str, torch.Tensor], cfg: Config
) -> tuple[torch.Tensor, Info]:
    """Low-level critics: V(s, dir) regresses with the expectile τ_low on min_i Q̄_i(s, a, dir)
    (Eq. 15); each Q_i(s, a, dir) on r + γ·V(s′, dir) (Eq. 16). `tg` = low_targets(...)."""
    s = b["s"]
    v = lv(torch.cat([s, dir_critic], -1)).squeeze(-1)
    loss_v = expectile_loss(tg["q_critic"] - v, cfg.low_expectile).mean()
    q = lq(torch.cat([s, b["a"], dir_critic], -1)).squeeze(-1)
    loss_q = (tg["reward"] + cfg.discount * tg["v_next"] - q).square().mean(-1).sum()
    return loss_v + loss_q, {
        "low_v_loss": loss_v.detach(),
        "low_q_loss": loss_q.detach(),
        "intrinsic_reward": tg["reward"].mean(),
    }


def low_actor_loss(
    la: GaussianHead, b: Batch, dir_actor: torch.Tensor, tg: dict[str, torch.Tensor], cfg: Config
) -> tuple[torch.Tensor, Info]:
    """Low-level actor, Eq. 13-14: AWR of π^ℓ(a | s, dir) with weight
    exp(β_low·(min_i Q̄_i(s, a, dir) − V(s, dir))). `tg` = low_targets(...)."""
    a = b["a"]
    adv = tg["q_actor"] - tg["v_actor"]
    if cfg.low_adv_norm:
        adv = adv / (adv.std() + 1e-6)
    w = awr_weights(adv, cfg.low_beta, cfg.awr_max_weight)
    x = body_frame.actor_input(b["s"], b["w"]) if cfg.ego else torch.cat([b["s"], dir_actor], -1)
    mean, log_std = la(x)
    loss = -(w * gaussian_log_prob(a, mean, log_std)).mean()
    return loss, {
        "low_actor_loss": loss.detach(),
        "low_adv": adv.mean(),
        "low_actor_mse": (mean.detach() - a).square().mean(),
    }


def policies_loss(nets: dict[str, nn.Module], b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """The policies stage (Alg. 3): high level (Eq. 8-10) and low level (Eq. 11, 13-16) in one graph.

    V(h_t, h_g) and π^h(h_t, h_g) are evaluated once and shared: the value by its loss and the
    actor's advantage, the actor's output by its loss and the low level's direction."""
    hv, hv_t, ha = nets["high_value"], nets["high_value_target"], nets["high_actor"]
    vae: SubgoalVAE | None = nets.get("vae") if cfg.use_subgoal_vae else None  # type: ignore[assignment]
    hg_in = torch.cat([b["h_t"], b["h_g"]], -1)
    v = hv(hg_in).squeeze(-1)
    actor_out = ha(hg_in)
    l_hv, i_hv = high_value_loss(v, hv_t, b, cfg)  # type: ignore[arg-type]
    l_ha, i_ha = high_actor_loss(actor_out, v, hv, vae, b, cfg)  # type: ignore[arg-type]
    dir_actor, dir_critic = low_directions(actor_out, vae, b, cfg)
    tg = low_targets(nets["low_q_target"], nets["low_v"], b, dir_actor, dir_critic)  # type: ignore[arg-type]
    l_lc, i_lc = low_critic_loss(nets["low_q"], nets["low_v"], b, dir_critic, tg, cfg)  # type: ignore[arg-type]
    l_la, i_la = low_actor_loss(nets["low_actor"], b, dir_actor, tg, cfg)  # type: ignore[arg-type]
    info = {**i_hv, **i_ha, **i_lc, **i_la, "subgoal_in_window": b["inside"].float().mean()}
    order = ("high_value_loss", "high_actor_loss", "low_v_loss", "low_q_loss", "low_actor_loss")
    return l_hv + l_ha + l_lc + l_la, {**{k: info[k] for k in order}, **info}


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    st = _State()
    obs, act = data.observations, data.actions
    B = cfg.batch_size
    psi, psi_t = nets["psi"], nets["psi_target"]
    vae: SubgoalVAE | None = nets.get("vae")  # type: ignore[assignment]

    # -- ψ ---------------------------------------------------------------------------------------------
    def psi_sample() -> Batch:
        idx = data.sample_indices(B)
        goal = data.sample_goals(idx, cfg.psi_goals, cfg.discount)
        return {"s": obs[idx], "s_next": obs[idx + 1], "g": obs[goal], "success": (idx == goal).float()}

    psi_update, psi_opt = _update(
        cfg,
        lambda b: psi_batch_loss(psi, psi_t, b, cfg),  # type: ignore[arg-type]
        [psi],
        [(psi_t, psi)],
        cfg.psi_target_tau,
    )

    # -- precompute h and the subgoal table -------------------------------------------------------
    def run_precompute() -> dict[str, Any]:
        data.h = precompute(psi, obs, member=0)
        step = (data.h[data.valid + 1] - data.h[data.valid]).norm(dim=-1)
        return {
            "states": data.size,
            "h_dim": int(data.h.shape[1]),
            "mean_step_distance": float(step.mean()),
            "max_step_distance": float(step.max()),
        }

    def run_subgoals() -> dict[str, Any]:
        if not cfg.td_aware_sampling:
            return {"mode": f"fixed-step c={cfg.fixed_subgoal_steps}"}
        assert data.h is not None
        st.sampler = TDSubgoalSampler(
            data,
            data.h,
            cfg.subgoal_distance - cfg.subgoal_window,
            cfg.subgoal_distance + cfg.subgoal_window,
            max_offset=cfg.subgoal_max_offset,
            offsets=cfg.subgoal_offsets,
        )
        s = st.sampler.stats
        return {
            "mode": "td-aware" + (f" offsets={list(cfg.subgoal_offsets)}" if cfg.subgoal_offsets else ""),
            "states_with_candidate": s.states_with_candidate,
            "mean_candidates": s.mean_candidates,
            "pairs": s.pairs,
        }

    out: list[Stage] = [
        Stage("psi", cfg.psi_steps, psi_sample, psi_update, optimizers={"adam": psi_opt}),
        Stage("precompute_h", run=run_precompute),
        Stage("subgoals", run=run_subgoals),
    ]

    # -- VAE ----------------------------------------------------------------------------------------------
    if vae is not None:

        def vae_sample() -> Batch:
            assert data.h is not None
            idx = data.sample_indices(B)
            sub, inside = _subgoals(cfg, data, st, idx)
            goal = data.sample_goals(idx, cfg.high_goals, cfg.discount)
            # The reparameterisation noise is drawn here, after the indices (the order it always had).
            eps = torch.randn(B, cfg.z_dim, generator=data.generator, device=data.device)
            h = data.h
            return {"h_t": h[idx], "h_sub": h[sub], "h_g": h[goal], "inside": inside, "eps": eps}

        vae_update, vae_opt = _update(cfg, lambda b: vae_batch_loss(vae, b, cfg), [vae])
        out.append(Stage("vae", cfg.vae_steps, vae_sample, vae_update, optimizers={"adam": vae_opt}))

    # -- anchors ------------------------------------------------------------------------------------------
    def run_anchors() -> dict[str, Any]:
        assert data.h is not None
        if not cfg.use_anchors:
            st.nearest_anchor = torch.arange(data.size, device=data.device)
            st.anchor_idx = None
            return {"mode": "all states (anchors off)"}
        from tdsg_learning import anchors

        res = anchors.build(
            data.h.cpu().numpy(),
            anchors.AnchorConfig(cfg.anchor_method, cfg.anchor_delta),
            device=str(data.device),
        )
        st.anchor_result = res
        idx = torch.as_tensor(res.indices, dtype=torch.int64, device=data.device)
        st.anchor_idx = idx
        st.nearest_anchor = idx[nearest_rows(data.h, data.h[idx])]
        cover = (data.h - data.h[st.nearest_anchor]).norm(dim=-1)
        summary = {k: v for k, v in res.summary().items() if isinstance(v, int | float | str)}
        return {
            **summary,
            "max_nearest_distance": float(cover.max()),
            "mean_nearest_distance": float(cover.mean()),
        }

    def anchor_artifacts(run_dir: Path) -> None:
        if st.anchor_idx is None:
            return
        assert data.h is not None
        from tdsg_learning import anchors

        if cfg.ego:
            write_subgoal_bank(run_dir, data, cfg.subgoal_bank)
        i = st.anchor_idx
        anchors.save(
            run_dir / rundir.ANCHORS,
            st.anchor_result,
            observations=data.raw_observations(i),
            h=data.h[i].cpu().numpy(),
        )

    out.append(Stage("anchors", run=run_anchors, artifacts=anchor_artifacts))

    # -- high + low level -----------------------------------------------------------------------------------
    def rl_sample() -> Batch:
        assert data.h is not None and st.nearest_anchor is not None
        h = data.h
        idx = data.sample_indices(B)
        goal = data.sample_goals(idx, cfg.high_goals, cfg.discount)
        sub, inside = _subgoals(cfg, data, st, idx)
        sub_a = st.nearest_anchor[sub]
        if cfg.high_cap_at_goal:
            sub, sub_a = cap_at_goal(data, idx, goal, sub, sub_a)
        rnd = data.sample_random_states(B)
        b = {
            "s": obs[idx],
            "a": act[idx],
            "s_next": obs[idx + 1],
            "h_t": h[idx],
            "h_next": h[idx + 1],
            "h_g": h[goal],
            "h_sub": h[sub],
            "h_sub_a": h[sub_a],
            "h_rand": h[rnd],
            "success": (idx == goal).float(),
            "inside": inside,
        }
        if cfg.ego:
            b["w"] = obs[sub]  # the subgoal's observation, for the torso-frame actor input
        if cfg.direction == "uniform":
            b["dir_uniform"] = data.uniform_directions(B, cfg.psi_dim)
        if cfg.direction == "policy" and cfg.direction_sample:
            b["eps"] = torch.randn(B, _high_out_dim(cfg), generator=data.generator, device=data.device)
        if cfg.low_hindsight > 0:
            u = torch.rand(B, generator=data.generator, device=data.device)
            b["hindsight"] = (u < cfg.low_hindsight)[:, None]
        return b

    hv, lq = nets["high_value"], nets["low_q"]
    rl_update, rl_opt = _update(
        cfg,
        lambda b: policies_loss(nets, b, cfg),
        [hv, nets["high_actor"], lq, nets["low_v"], nets["low_actor"]],
        [(nets["high_value_target"], hv), (nets["low_q_target"], lq)],
    )
    if cfg.actor_ema > 0:
        step_fn = rl_update

        def rl_update(b: Batch) -> Info:  # the step, then the actors' Polyak averages
            info = step_fn(b)
            soft_update(nets["high_actor_ema"], nets["high_actor"], 1.0 - cfg.actor_ema)
            soft_update(nets["low_actor_ema"], nets["low_actor"], 1.0 - cfg.actor_ema)
            return info

    out.append(Stage("policies", cfg.rl_steps, rl_sample, rl_update, optimizers={"adam": rl_opt}))
    return out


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
        if self.device.type == "cpu" and not cfg.ego:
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

    @torch.inference_mode()
    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = body_frame.actor_input(obs, cond) if self.config.ego else torch.cat([obs, cond], -1)
        return self.low_actor.trunk(x).clamp(-1.0, 1.0)

    def subgoal_conditioner(self) -> Any:
        """unit(ψ(w) − ψ(s)): the direction Eq. 12/17 builds for an explicit subgoal state w; with
        low_inputs='ego_subgoal' the low level is conditioned on the subgoal state w itself."""
        if self.config.ego:
            return lambda s, w: w
        n = self.normalize_tensor
        return lambda s, w: unit(self.psi(n(w)) - self.psi(n(s)))

    def learned_distance(self) -> Any:
        n = self.normalize_tensor
        return lambda s, g: (self.psi(n(s)) - self.psi(n(g))).norm(dim=-1)

    @torch.inference_mode()
    def _subgoal_observation(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor | None:
        if self._anchor_h is None or self.anchor_observations is None:
            return None
        _, h_hat, _ = self._subgoal_h(obs, goal)
        k = nearest_rows(h_hat, self._anchor_h)
        return torch.as_tensor(self.anchor_observations, device=self.device)[k]
