"""TDSG's config (every field commented), its per-preset values and the networks it sizes.

Part of the TDSG agent (`tdsg_learning.agents.tdsg`, which re-exports `Config`, `config_for` and
`build_networks`); the losses are in `tdsg_losses`, the deployed Policy in `tdsg_policy`.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

from torch import nn

from tdsg_learning.data.sampling import GoalMix
from tdsg_learning.nn import body_frame, cnn
from tdsg_learning.nn.nets import MLP, GaussianHead
from tdsg_learning.nn.td_repr import EXPECTILE_SIGNS, build_psi
from tdsg_learning.nn.vae import SubgoalVAE
from tdsg_learning.training import presets

DIRECTIONS = ("policy", "dataset", "uniform")
LOW_INPUTS = ("direction", "ego_subgoal")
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
    actor_layer_norm: bool = True  # LayerNorm in both actor MLPs (paper §7.2); False: none, as OGBench's
    # actors (issue 29's architecture-parity switch; state-vector actors only)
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
    actor_ema_start: float = 0.0  # the averages begin this fraction of the way through the policies
    # stage, at the actors' weights then (0: from its first step); needs actor_ema > 0 and fixed steps
    # -- learning-rate schedule (training.schedules, issue 27; off by default) --------------------------
    lr_decay_last: float = 0.0  # > 0: over this last fraction of each gradient stage (ψ, VAE, policies)
    # the learning rate follows a cosine from lr to lr_min; needs fixed step counts (no --minutes)
    lr_min: float = 0.0  # where the cosine ends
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
    # -- camera observations (issue 32; nn.cnn, docs/cameras.md; the fields as agents/gcbc.py's) ---------
    encoder: str = "none"  # none: state vectors; small (CPUs) | impala (OGBench): ψ and the low-level critics
    # and actor read the state's frame through their own image encoder (the high level and the VAE work
    # in ψ-space as always)
    encoder_dim: int = 256  # image features each encoder hands its MLP
    crop_pad: int = 4  # random-crop augmentation in training: frames shift by up to this many pixels; 0: off
    proprio: bool = False  # with an encoder: the state's features after x, y beside each frame's features
    image_shape: tuple[int, ...] = ()  # [H, W, C] of the frames; set by the trainer from the dataset

    def __post_init__(self) -> None:
        self.hidden = tuple(self.hidden)
        self.image_shape = tuple(self.image_shape)
        cnn.check_encoder_fields(self)
        if self.encoder != "none" and self.low_inputs != "direction":
            raise ValueError("low_inputs: only 'direction' with an image encoder (ego_subgoal reads xy)")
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
    raw_inputs = not overrides.get("obs_norm") and overrides.get("use_anchors", True)
    if overrides.get("encoder", "none") != "none":  # camera runs: the ant's proprio, eager updates
        cfg = dataclasses.replace(cfg, proprio=presets.family(env) == "antmaze", fast=False)
        raw_inputs = False  # no torso-frame low level on frames
    if presets.legged_defaults(preset, env) and raw_inputs:
        # The ant: a torso-frame low level on subgoal states and goal-capped high-level targets took
        # the antmaze-medium suite from 31% to 95% at the same steps (docs/results/antmaze-subgoal-pool).
        cfg = dataclasses.replace(cfg, low_inputs="ego_subgoal", high_cap_at_goal=True)
    bad = set(overrides) - {f.name for f in dataclasses.fields(Config)}
    if bad:
        raise ValueError(f"unknown TDSG config field(s): {', '.join(sorted(bad))}")
    return dataclasses.replace(cfg, **overrides)


def gradient_stage_names(cfg: Config) -> list[str]:
    """The gradient stages `cfg` trains, in order (no VAE stage when the VAE is off)."""
    return ["psi", *(["vae"] if cfg.use_subgoal_vae else []), "policies"]


def low_in_dim(cfg: Config, obs_dim: int) -> int:
    if cfg.ego:
        body_frame.check_body(obs_dim, "tdsg low_inputs='ego_subgoal'")
        return body_frame.STATE_DIM + body_frame.GOAL_DIM
    return obs_dim + cfg.psi_dim


def high_out_dim(cfg: Config) -> int:
    return cfg.z_dim if cfg.use_subgoal_vae else cfg.psi_dim


def _camera_net(cfg: Config, obs_dim: int, act_dim: int, name: str) -> nn.Module:
    """ψ, the low Q, V or actor of a camera run: on packed observations (`nn.cnn.pack`), each with its
    own image encoder (`cnn.PackedMLP`)."""
    d, ecfg, shape = cfg.psi_dim, cnn.encoder_config(cfg), cnn.frame_shape(cfg)
    p = cnn.proprio_dim(cfg, obs_dim)
    if name == "psi":
        return cnn.PackedMLP(ecfg, shape, p, 0, cfg.hidden, d, ensemble=cfg.psi_ensemble)
    if name == "low_q":
        return cnn.PackedMLP(ecfg, shape, p, act_dim + d, cfg.hidden, 1, ensemble=cfg.low_q_ensemble)
    if name == "low_v":
        return cnn.PackedMLP(ecfg, shape, p, d, cfg.hidden, 1)
    actor = GaussianHead(1, (1,), act_dim, state_dependent_std=False)
    actor.trunk = cnn.PackedMLP(ecfg, shape, p, d, cfg.hidden, act_dim)  # its head on a packed state
    return actor


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    """Every network of TDSG, by name (the names key weights.safetensors)."""
    d = cfg.psi_dim
    cam = cfg.encoder != "none"  # camera runs: the state networks read packed frames (in the same order)
    psi = _camera_net(cfg, obs_dim, act_dim, "psi") if cam else build_psi(
        obs_dim, cfg.hidden, d, cfg.psi_ensemble)  # fmt: skip
    high_value = MLP(2 * d, cfg.hidden, 1, ensemble=cfg.high_value_ensemble)
    ln = cfg.actor_layer_norm
    low_q = _camera_net(cfg, obs_dim, act_dim, "low_q") if cam else MLP(
        obs_dim + act_dim + d, cfg.hidden, 1, ensemble=cfg.low_q_ensemble)  # fmt: skip
    nets: dict[str, nn.Module] = {
        "psi": psi,
        "psi_target": copy.deepcopy(psi),
        "high_value": high_value,
        "high_value_target": copy.deepcopy(high_value),
        "high_actor": GaussianHead(2 * d, cfg.hidden, high_out_dim(cfg), False, layer_norm=ln),
        "low_q": low_q,
        "low_q_target": copy.deepcopy(low_q),
        "low_v": _camera_net(cfg, obs_dim, act_dim, "low_v") if cam else MLP(obs_dim + d, cfg.hidden, 1),
        "low_actor": _camera_net(cfg, obs_dim, act_dim, "low_actor") if cam else GaussianHead(
            low_in_dim(cfg, obs_dim), cfg.hidden, act_dim, False, layer_norm=ln),  # fmt: skip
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
