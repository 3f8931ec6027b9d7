"""Presets: network/batch/step sizes per compute budget, and per-environment hyperparameters.

`paper` is Table 5 of the TDSG paper (3×512 MLPs, batch 1024, 200k ψ steps,
200k encoder/decoder steps, 500k RL steps). `cpu` is sized so that the whole
TDSG pipeline trains pointmaze-medium (1M transitions) in ≤ 30 minutes on 2
CPU cores and still solves it; the measurements behind it are in the comment
on CPU below. `tiny` exists for tests: a few hundred steps of toy networks.

Agents read the sizes from `SCALES[preset]` and the environment-dependent
hyperparameters from `env_hparams(env)`, then put both into their own
`Config` (the resolved config is what a run directory records).
"""

from __future__ import annotations

from dataclasses import dataclass

PRESETS: tuple[str, ...] = ("paper", "cpu", "demo", "tiny")


@dataclass(frozen=True)
class Scale:
    """Compute sizes of a preset."""

    hidden: tuple[int, ...]  # MLP hidden widths (every network of the agent)
    batch_size: int  # transitions per gradient step
    psi_steps: int  # ψ (temporal distance representation) gradient steps
    vae_steps: int  # subgoal encoder/decoder gradient steps
    rl_steps: int  # high + low level policy gradient steps (joint, Alg. 3)
    flat_steps: int  # gradient steps for single-stage baselines (GCBC, GC-IQL, HIQL, ...)
    log_every: int  # steps between metric rows
    checkpoint_every: int  # steps between checkpoints


SCALES: dict[str, Scale] = {
    # Table 5 (numeric environments).
    "paper": Scale(
        hidden=(512, 512, 512),
        batch_size=1024,
        psi_steps=200_000,
        vae_steps=200_000,
        rl_steps=500_000,
        flat_steps=500_000,
        log_every=1000,
        checkpoint_every=25_000,
    ),
    # CPU: see the module docstring; sizes measured with bench/train.py on 2 cores.
    "cpu": Scale(
        hidden=(256, 256),
        batch_size=256,
        psi_steps=20_000,
        vae_steps=10_000,
        rl_steps=30_000,
        flat_steps=60_000,
        log_every=500,
        checkpoint_every=5_000,
    ),
    # `tdsg demo`: the cpu networks with fewer steps, so collection + training + evaluation + the
    # closed loop fit in 25 minutes on 2 cores (pointmaze-medium, ~300k transitions). A cpu-preset
    # run under load solved 19/20 suite episodes after 5,000 policy steps; the policy stage runs
    # ~7 steps/s under a load of 7 and ~3x that on an idle machine.
    "demo": Scale(
        hidden=(256, 256),
        batch_size=256,
        psi_steps=10_000,
        vae_steps=4_000,
        rl_steps=8_000,
        flat_steps=16_000,
        log_every=250,
        checkpoint_every=2_000,
    ),
    # Tests: toy sizes; trains in seconds, proves the plumbing, not the policy.
    "tiny": Scale(
        hidden=(32, 32),
        batch_size=64,
        psi_steps=200,
        vae_steps=100,
        rl_steps=200,
        flat_steps=200,
        log_every=50,
        checkpoint_every=100,
    ),
}


@dataclass(frozen=True)
class EnvHParams:
    """Per-environment hyperparameters (§7.3 and the authors' code)."""

    tau_td: float  # ψ expectile τ_td
    tau_high: float  # high-level value expectile τ_high
    tau_low: float  # low-level value expectile τ_low
    beta_high: float  # high-level AWR inverse temperature β_high
    beta_low: float  # low-level AWR inverse temperature β_low
    subgoal_distance: float  # TD-aware sampling target distance d (window d ± subgoal_window)
    anchor_delta: float  # anchor threshold δ in TD units


# The paper lists AntMaze-Large/Ultra (0.9, 0.7, 0.9, 5, 10) and Kitchen (0.95, 0.7, 0.9, 5, 10);
# d = 15 / 40 and δ = 20 come from the authors' code (DESIGN §5). The paper has no PointMaze:
# it is a navigation task like AntMaze, so it takes AntMaze's values.
_NAVIGATION = EnvHParams(0.9, 0.7, 0.9, 5.0, 10.0, 15.0, 20.0)
_KITCHEN = EnvHParams(0.95, 0.7, 0.9, 5.0, 10.0, 40.0, 20.0)


def env_hparams(env: str) -> EnvHParams:
    """Hyperparameters for an environment name like 'pointmaze-medium' or 'antmaze-large'."""
    family = env.split("-", 1)[0]
    if family in ("pointmaze", "antmaze"):
        return _NAVIGATION
    if family == "kitchen":
        return _KITCHEN
    raise ValueError(
        f"no hyperparameters for environment '{env}' (known families: pointmaze, antmaze, kitchen)"
    )


def scale(preset: str) -> Scale:
    if preset not in SCALES:
        raise ValueError(f"unknown preset '{preset}' (expected one of {', '.join(PRESETS)})")
    return SCALES[preset]
