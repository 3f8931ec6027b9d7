"""HILP: Hilbert representations and latent-conditioned policies (Park, Kreiman, Levine 2024).

One stage trains, jointly as the authors' code does:
  φ      V(s, g) = −‖φ(s) − φ(g)‖ (2-member ensemble over φ, target copy): action-free
         expectile regression, r = 0 at the goal / −1 elsewhere, asymmetry from the
         target ensemble's advantage; goals 0.625 geometric future / 0.375 random.
  skill  for a latent z uniform on the unit sphere, intrinsic reward
         r = ⟨φ(s′) − φ(s), z⟩ (φ without gradient); IQL critics Q(s, a, z) (2 members,
         target copy) and V(s, z) (V ← expectile of min Q̄, Q ← r + γ·V(s′, z), no
         terminal mask), and an AWR actor π(a | s, z) with weight exp(β·(min Q̄ − V)).
Acting on a goal: z = (φ(g) − φ(s)) / ‖φ(g) − φ(s)‖, a = π mean (zero-shot goal reaching).
φ is member 0 of the ensemble.

Defaults = the authors' hilp_gcrl code: φ dim 32, expectile 0.95, skill
expectile 0.9, skill temperature 10, γ = skill γ = 0.99, τ = 0.005, lr 3e-4,
3×512 LayerNorm MLPs, learned state-independent actor std.

Camera observations (`encoder: small|impala`, issue 32): a batch's states are packed frames
(`nn.cnn.pack`, one crop per sample), which φ and the skill Q, V and actor read through their own
image encoders (`cnn.PackedMLP`), as TDSG's ψ and low level do.

Deviations: preset sizes and step counts; OGBench's γ = 0.995 on giant mazes
is applied to φ (as to every baseline here) but not to the skill critics.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.agents import _baseline as bl
from tdsg_learning.agents.base import BasePolicy, Stage
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import cnn
from tdsg_learning.nn.losses import awr_weights, expectile_loss, intrinsic_reward, td_value, unit
from tdsg_learning.nn.nets import MLP, GaussianHead, gaussian_log_prob
from tdsg_learning.nn.td_repr import ensemble_value_loss
from tdsg_learning.training import rundir

# The config field that holds each gradient stage's step count (calibrated budgets set it).
STEP_FIELDS = {"hilp": "steps"}
VALUE_METRIC = "v_mean"  # the logged value estimate whose end-of-run trend bench tables check

@dataclass
class Config:
    hidden: tuple[int, ...] = (512, 512, 512)  # every MLP
    batch_size: int = 1024  # transitions per step
    lr: float = 3e-4  # Adam, all networks
    steps: int = 1_000_000  # gradient steps (presets set fewer)
    discount: float = 0.99  # γ of the φ value (0.995 on giant mazes; config_for applies it)
    target_tau: float = 0.005  # soft updates (φ value target and skill Q target)
    phi_dim: int = 32  # latent dimension of φ and of skills z
    expectile: float = 0.95  # φ value expectile
    p_trajectory: float = 0.625  # φ goals: Geom(1 − γ) future state
    p_random: float = 0.375  # φ goals: random dataset state
    skill_expectile: float = 0.9  # skill V expectile
    skill_temperature: float = 10.0  # skill actor AWR inverse temperature
    skill_discount: float = 0.99  # γ of the skill critics
    awr_max_weight: float = 100.0  # clip of exp(β·A)
    actor_layer_norm: bool = True  # LayerNorm in the actor MLPs (TDSG paper §7.2: every baseline's
    # layers alike); False: OGBench's actors, which have none (issue 29's architecture-parity switch)
    fast: bool = True  # compiled fused update (updates.make_update); False: the eager reference path
    bf16_matmul: bool = True  # fast path: float32 matmuls on bf16 units, float32 accumulation
    obs_norm: bool = False  # networks read (s − mean) / std from dataset statistics (data.normalization)
    # -- camera observations (issue 32; nn.cnn, docs/cameras.md; the fields as agents/gcbc.py's) ----------
    encoder: str = "none"  # none: state vectors; small (CPUs) | impala (OGBench): φ and the skill networks
    # read the state's frame through their own image encoder (nn.cnn.PackedMLP)
    encoder_dim: int = 256  # image features each encoder hands its MLP
    crop_pad: int = 4  # random-crop augmentation in training: frames shift by up to this many pixels; 0: off
    proprio: bool = False  # with an encoder: the state's features after x, y beside the frame's features
    image_shape: tuple[int, ...] = ()  # [H, W, C] of the frames; set by the trainer from the dataset

    def __post_init__(self) -> None:
        self.hidden = tuple(self.hidden)
        self.image_shape = tuple(self.image_shape)
        cnn.check_encoder_fields(self)


def config_for(preset: str, env: str, **overrides: Any) -> Config:
    return bl.resolve(Config, "hilp", preset, env, overrides, **bl.camera_defaults(env, overrides))


def _camera_net(cfg: Config, obs_dim: int, act_dim: int, name: str) -> nn.Module:
    """φ, the skill Q, V or actor of a camera run, on packed states (`cnn.PackedMLP`)."""
    ecfg, shape, d = cnn.encoder_config(cfg), cnn.frame_shape(cfg), cfg.phi_dim
    p = cnn.proprio_dim(cfg, obs_dim)
    if name == "phi":
        return cnn.PackedMLP(ecfg, shape, p, 0, cfg.hidden, d, ensemble=2)
    if name == "q":
        return cnn.PackedMLP(ecfg, shape, p, act_dim + d, cfg.hidden, 1, ensemble=2)
    if name == "v":
        return cnn.PackedMLP(ecfg, shape, p, d, cfg.hidden, 1)
    actor = GaussianHead(1, (1,), act_dim, state_dependent_std=False)
    actor.trunk = cnn.PackedMLP(ecfg, shape, p, d, cfg.hidden, act_dim)
    return actor


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    cam = cfg.encoder != "none"  # camera runs: the same networks on packed frames, built in the same order
    phi = _camera_net(cfg, obs_dim, act_dim, "phi") if cam else MLP(
        obs_dim, cfg.hidden, cfg.phi_dim, ensemble=2)  # fmt: skip
    q = _camera_net(cfg, obs_dim, act_dim, "q") if cam else MLP(
        obs_dim + act_dim + cfg.phi_dim, cfg.hidden, 1, ensemble=2)  # fmt: skip
    return {
        "phi": phi,
        "phi_target": bl.frozen(copy.deepcopy(phi)),
        "skill_q": q,
        "skill_q_target": bl.frozen(copy.deepcopy(q)),
        "skill_v": _camera_net(cfg, obs_dim, act_dim, "v") if cam else MLP(
            obs_dim + cfg.phi_dim, cfg.hidden, 1),  # fmt: skip
        "skill_actor": _camera_net(cfg, obs_dim, act_dim, "actor") if cam else GaussianHead(
            obs_dim + cfg.phi_dim, cfg.hidden, act_dim, False, layer_norm=cfg.actor_layer_norm),  # fmt: skip
    }


def phi_loss(phi: MLP, phi_t: MLP, b: dict[str, torch.Tensor], cfg: Config):
    n = b["s"].shape[0]
    with torch.no_grad():
        pt = phi_t(torch.cat([b["s_next"], b["g"], b["s"]], 0))
        nv_t = td_value(pt[:, :n], pt[:, n : 2 * n])
        v_t = td_value(pt[:, 2 * n :], pt[:, n : 2 * n])
    p = phi(torch.cat([b["s"], b["g"]], 0))
    v = td_value(p[:, :n], p[:, n:])
    loss = ensemble_value_loss(
        v, nv_t, v_t, b["reward"], b["mask"], cfg.discount, cfg.expectile, "target_advantage"
    )
    return loss, {"phi_loss": loss.detach(), "v_mean": v.detach().mean(), "v_min": v.detach().min()}


def skill_losses(nets: dict[str, nn.Module], b: dict[str, torch.Tensor], cfg: Config):
    phi, q, q_t, v, actor = (
        nets["phi"],
        nets["skill_q"],
        nets["skill_q_target"],
        nets["skill_v"],
        nets["skill_actor"],
    )
    s, a, s_next, z = b["s"], b["a"], b["s_next"], b["z"]
    n = s.shape[0]
    with torch.no_grad():
        ph = phi(torch.cat([s, s_next], 0))[0]  # member 0, no gradient into φ
        r = intrinsic_reward(ph[:n], ph[n:], z)
        saz = torch.cat([s, a, z], -1)
        q_min_t = q_t(saz).squeeze(-1).min(0).values
        target = r + cfg.skill_discount * v(torch.cat([s_next, z], -1)).squeeze(-1)
    v_s = v(torch.cat([s, z], -1)).squeeze(-1)
    loss_v = expectile_loss(q_min_t - v_s, cfg.skill_expectile).mean()
    qs = q(saz).squeeze(-1)
    loss_q = (qs - target).square().mean(-1).sum()
    adv = q_min_t - v_s.detach()
    w = awr_weights(adv, cfg.skill_temperature, cfg.awr_max_weight)
    mean, log_std = actor(torch.cat([s, z], -1))
    loss_a = -(w * gaussian_log_prob(a, mean, log_std)).mean()
    info = {
        "skill_v_loss": loss_v.detach(),
        "skill_q_loss": loss_q.detach(),
        "skill_actor_loss": loss_a.detach(),
        "skill_adv": adv.mean(),
        "intrinsic_reward": r.mean(),
        "mse": (mean.detach() - a).square().mean(),
    }
    return loss_v + loss_q + loss_a, info


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    train_nets = [nets[k] for k in ("phi", "skill_q", "skill_v", "skill_actor")]
    mix = bl.goal_mix(0.0, cfg.p_trajectory, cfg.p_random, True)
    act = data.actions
    if cfg.encoder != "none":
        cnn.check_frames(cfg, data.image_shape, "hilp")

    def sample() -> dict[str, torch.Tensor]:
        n = cfg.batch_size
        idx = data.sample_indices(n)
        goal = data.sample_goals(idx, mix, cfg.discount)
        reward, mask = bl.gc_reward(idx, goal)
        states = bl.packed_rows(cfg, data, {"s": idx, "s_next": idx + 1, "g": goal})  # camera: packed frames
        return {**states, "a": act[idx], "reward": reward, "mask": mask,
                "z": data.uniform_directions(n, cfg.phi_dim)}  # fmt: skip

    def loss(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        lp, ip = phi_loss(nets["phi"], nets["phi_target"], b, cfg)  # type: ignore[arg-type]
        ls, is_ = skill_losses(nets, b, cfg)
        return lp + ls, {**ip, **is_}

    targets = [(nets["phi_target"], nets["phi"]), (nets["skill_q_target"], nets["skill_q"])]
    update, opt = bl.updater(cfg, loss, train_nets, targets=targets)
    return [Stage("hilp", cfg.steps, sample, update, optimizers={"adam": opt})]


class Policy(BasePolicy):
    """subgoal(obs, goal) → unit latent direction φ(g) − φ(s); act(obs, z) → π mean."""

    method = "hilp"
    subgoal_frames = True  # a camera run's φ(s) reads the state's frame

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        super().__init__(run_dir, record, device)
        cfg = Config(**record["config"])
        self.config = cfg
        nets = build_networks(cfg, self.obs_dim, self.act_dim)
        nets = {k: nets[k] for k in ("phi", "skill_actor")}
        rundir.load_weights(self.run_dir / rundir.WEIGHTS, nets)
        self.phi = nets["phi"].member(0).to(self.device).eval()  # type: ignore[operator]
        self.actor = nets["skill_actor"].to(self.device).eval()
        self.cond_dim = cfg.phi_dim

    @torch.inference_mode()
    def _subgoal(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        n = obs.shape[0]
        p = self.phi(torch.cat([obs, goal], 0))
        return unit(p[n:] - p[:n])

    @torch.inference_mode()
    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.actor.trunk(torch.cat([obs, cond], -1)).clamp(-1.0, 1.0)

    # -- camera runs: the states packed with their frames (nn.cnn.pack), then as for state vectors -------
    def _packed(self, obs: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return cnn.pack(frames, cnn.proprio_of(obs, self.config.proprio))

    @torch.inference_mode()
    def _subgoal_image(self, obs: torch.Tensor, goal: torch.Tensor, goal_frames: torch.Tensor,
                       frames: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        if frames is None:
            raise ValueError(f"image: this {self.method} run's φ reads the state's camera frame too")
        return self._subgoal(self._packed(obs, frames), self._packed(goal, goal_frames))

    @torch.inference_mode()
    def _act_image(self, obs: torch.Tensor, cond: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return self._act(self._packed(obs, frames), cond)
