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

Camera observations (`encoder: small|impala`, issue 32): a batch's states are packed frames
(`nn.cnn.pack`: the cropped frame flattened, then the proprio; one crop per sample for all its
states), which ψ and the low-level Q, V and actor read through their own image encoders
(`cnn.PackedMLP`); h = ψ(frame) is computed in chunks from the memory map, and everything in
ψ-space (VAE, anchors, high level) is unchanged.

The agent module (`tdsg_learning.agents.base.Agent`) in four files, read in this order: its config
and networks (`tdsg_config`), one short loss function per equation (`tdsg_losses`), the stages that
compose them (here), and the deployed Policy (`tdsg_policy`). This module re-exports what the
agent contract and callers name (`Config`, `config_for`, `build_networks`, `Policy`, ...).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.agents.base import Batch, LossFn, Stage
from tdsg_learning.agents.tdsg_config import (
    DIRECTIONS,
    EGO_POOLS,
    LOW_INPUTS,
    SUBGOAL_BANK,
    Config,
    build_networks,
    config_for,
    gradient_stage_names,
    high_out_dim,
)
from tdsg_learning.agents.tdsg_losses import (
    cap_at_goal,
    nearest_rows,
    policies_loss,
    psi_batch_loss,
    vae_batch_loss,
)
from tdsg_learning.agents.tdsg_policy import Policy, add_subgoal_bank, write_subgoal_bank
from tdsg_learning.data.sampling import GCDataset, TDSubgoalSampler
from tdsg_learning.nn import cnn
from tdsg_learning.nn.td_repr import precompute
from tdsg_learning.nn.vae import SubgoalVAE
from tdsg_learning.training import rundir, schedules, updates

# The agent contract (agents.base.Agent) and what callers name, defined in the other tdsg_* files.
__all__ = [
    "DEPLOYMENT_FIELDS", "DIRECTIONS", "EGO_POOLS", "LOW_INPUTS", "STEP_FIELDS", "SUBGOAL_BANK",
    "TIME_SHARES", "VALUE_METRIC", "Config", "Policy", "add_subgoal_bank", "build_networks", "cap_at_goal",
    "config_for", "gradient_stage_names", "nearest_rows", "stages",
]  # fmt: skip

# Shares of a time budget (`tdsg train --minutes`) per gradient stage. From the cpu-steps preset's
# measured stage times at HIQL's budget (table1-quick's tdsg-equal-time row, the best TDSG there):
# ψ 60k steps ≈ 39%, VAE 10k ≈ 5%, policies 40k ≈ 56%; the VAE gets a little more room here.
TIME_SHARES = {"psi": 0.35, "vae": 0.10, "policies": 0.55}
# The config field that holds each gradient stage's step count (calibrated budgets set it).
STEP_FIELDS = {"psi": "psi_steps", "vae": "vae_steps", "policies": "rl_steps"}
VALUE_METRIC = "high_v"  # the logged value estimate whose end-of-run trend bench tables check
# Config fields only the Policy reads: `tdsg eval --set` may change them on a trained run.
DEPLOYMENT_FIELDS = ("direct_goal", "ego_pool")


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


def _rows(cfg: Config, data: GCDataset, rows: dict[str, torch.Tensor]) -> Batch:
    """The states of a batch: observation rows, or (camera runs) packed frames with one crop per sample."""
    if cfg.encoder == "none":
        return {k: data.observations[idx] for k, idx in rows.items()}
    n = next(iter(rows.values())).numel()
    crop = data.crop_offsets(n, cfg.crop_pad)
    pad = cfg.crop_pad
    return {k: cnn.pack(data.frames(idx), _proprio(cfg, data, idx), pad, crop) for k, idx in rows.items()}


def _proprio(cfg: Config, data: GCDataset, idx: torch.Tensor) -> torch.Tensor | None:
    return data.observations[idx, cnn.PROPRIO_FROM :] if cfg.proprio else None


@torch.inference_mode()
def _precompute_frames(cfg: Config, data: GCDataset, psi: nn.Module, chunk: int = 1024) -> torch.Tensor:
    """h = ψ_0(frame) for every dataset state, `chunk` frames at a time from the memory map."""
    net = psi.member(0)
    out = []
    for lo in range(0, data.size, chunk):
        idx = torch.arange(lo, min(lo + chunk, data.size), device=data.device)
        out.append(net(cnn.pack(data.frames(idx), _proprio(cfg, data, idx))))
    return torch.cat(out, 0).clone()


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    """The stages in the module docstring's order, each built by its own function below; the one-shot
    stages leave what later stages read in one shared `_State`."""
    st = _State()
    if cfg.encoder != "none":
        cnn.check_frames(cfg, data.image_shape, "tdsg")
    out = [_psi_stage(cfg, data, nets), _precompute_stage(cfg, data, nets), _subgoal_stage(cfg, data, st)]
    vae: SubgoalVAE | None = nets.get("vae")  # type: ignore[assignment]
    if vae is not None:
        out.append(_vae_stage(cfg, data, vae, st))
    out.append(_anchor_stage(cfg, data, st))
    out.append(_policies_stage(cfg, data, nets, st))
    return out


def _psi_stage(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> Stage:
    """ψ by Eq. 4 with its target network."""
    B = cfg.batch_size
    psi, psi_t = nets["psi"], nets["psi_target"]

    def psi_sample() -> Batch:
        idx = data.sample_indices(B)
        goal = data.sample_goals(idx, cfg.psi_goals, cfg.discount)
        states = _rows(cfg, data, {"s": idx, "s_next": idx + 1, "g": goal})
        return {**states, "success": (idx == goal).float()}

    psi_update, psi_opt = _update(
        cfg,
        lambda b: psi_batch_loss(psi, psi_t, b, cfg),  # type: ignore[arg-type]
        [psi],
        [(psi_t, psi)],
        cfg.psi_target_tau,
    )
    return Stage("psi", cfg.psi_steps, psi_sample, psi_update, optimizers={"adam": psi_opt},
                 schedule=schedules.for_stage(cfg, cfg.psi_steps, [psi_opt]))  # fmt: skip


def _precompute_stage(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> Stage:
    """h = ψ_0(s) for the whole dataset, kept on data.h for every later stage."""
    obs, psi = data.observations, nets["psi"]

    def run_precompute() -> dict[str, Any]:
        camera = cfg.encoder != "none"
        data.h = _precompute_frames(cfg, data, psi) if camera else precompute(psi, obs, member=0)
        step = (data.h[data.valid + 1] - data.h[data.valid]).norm(dim=-1)
        return {
            "states": data.size,
            "h_dim": int(data.h.shape[1]),
            "mean_step_distance": float(step.mean()),
            "max_step_distance": float(step.max()),
        }

    return Stage("precompute_h", run=run_precompute)


def _subgoal_stage(cfg: Config, data: GCDataset, st: _State) -> Stage:
    """The TD-aware candidate table of Alg. 1 (st.sampler), or nothing for fixed-step subgoals."""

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

    return Stage("subgoals", run=run_subgoals)


def _vae_stage(cfg: Config, data: GCDataset, vae: SubgoalVAE, st: _State) -> Stage:
    """The subgoal encoder/decoder, Eq. 6-7."""
    B = cfg.batch_size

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
    return Stage("vae", cfg.vae_steps, vae_sample, vae_update, optimizers={"adam": vae_opt},
                 schedule=schedules.for_stage(cfg, cfg.vae_steps, [vae_opt]))  # fmt: skip


def _anchor_stage(cfg: Config, data: GCDataset, st: _State) -> Stage:
    """Alg. 2 on h and each state's nearest anchor (st.nearest_anchor); the anchors file as artifact."""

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

    return Stage("anchors", run=run_anchors, artifacts=anchor_artifacts)


def _policies_stage(cfg: Config, data: GCDataset, nets: dict[str, nn.Module], st: _State) -> Stage:
    """The high level (Eq. 8-10) and the low level (Eq. 11, 13-16), one optimizer for both."""
    obs, act, B = data.observations, data.actions, cfg.batch_size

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
            **_rows(cfg, data, {"s": idx, "s_next": idx + 1}),
            "a": act[idx],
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
            b["eps"] = torch.randn(B, high_out_dim(cfg), generator=data.generator, device=data.device)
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
    # The actors' Polyak averages (actor_ema, from actor_ema_start on) follow each step; the Policy runs them.
    rl_schedule = schedules.for_stage(cfg, cfg.rl_steps, [rl_opt], nets, ("high_actor", "low_actor"))
    return Stage("policies", cfg.rl_steps, rl_sample, rl_update, optimizers={"adam": rl_opt},
                 schedule=rl_schedule)  # fmt: skip
