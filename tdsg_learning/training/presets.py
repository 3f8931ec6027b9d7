"""Presets: network/batch/step sizes per compute budget, and per-environment hyperparameters.

`paper` is Table 5 of the TDSG paper (3×512 MLPs, batch 1024, 200k ψ steps,
200k encoder/decoder steps, 500k RL steps). `tiny` exists for tests: a few
hundred steps of toy networks (proves the plumbing, not the policy).

`cpu` is sized so that the whole TDSG pipeline trains pointmaze-medium (1M
transitions, 1000 × 1001 oracle steps) in ≤ 30 minutes on 2 CPU cores and
still solves it. Measured 2026-12-15 with torch 2.13 CPU and 1 thread
(benchmarks/train.py; `--threads 1` beats torch's 2 OpenMP threads on a shared box):
  - 2×256 MLPs, batch 256 (HIQL's small OGBench setting). Grad steps/s at
    load average 1.4 (≈ idle): ψ 99, VAE 119, high + low policies 46; under
    a load of 5-13 from other jobs the wall-clock rates were 2-4× lower. The
    paper's 3×512 at batch 1024 runs ψ 5.2, VAE 9.2, policies 3.0 steps/s
    (≈ 60 h for Table 5's step counts: paper scale is for GPUs).
  - ψ 20k steps: Spearman 0.96 between ‖ψ(s) − ψ(g)‖ and fine-grid BFS
    distance (goals at rest; 0.90 between moving dataset states); the TD
    distance per env step is ≈ 1.18.
  - VAE 10k steps: reconstruction RMSE ≈ 0.11 TD units.
  - One-shot stages on 1M states: precompute h 5 s, TD-aware subgoal table
    (200 offsets) 9 s (99% of states have an in-window later state, ≈ 14
    candidates each), anchors 2 s (δ = 20: 52 anchors).
  - Policies: success on the medium suite / 50 random pairs (≥ 6 cells apart),
    10 episodes per task, by RL step: 5k 92% / 64%, 10k 90% / 82%,
    15k 80% / 92% (task 2 flips all-or-nothing between checkpoints, as
    DESIGN §4 warns).
  - `tdsg train --preset cpu --threads 1` on pointmaze-medium 1M, end to end:
    13 min 50 s wall, 12.4 min CPU at load average 4-5 (≈ 11 min when idle).
  - `subgoal_max_offset` = 200 for cpu (see agents/tdsg.py).

Agents read the sizes from `SCALES[preset]` and the environment-dependent
hyperparameters from `env_hparams(env)`, then put both into their own
`Config` (the resolved config is what a run directory records).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

PRESETS: tuple[str, ...] = ("paper", "cpu", "cpu-steps", "demo", "tiny")
# One line per preset for CLI help (`tdsg train --help` lists them from here).
PRESET_HELP: dict[str, str] = {
    "paper": "Table 5 of the paper (3×512, batch 1024; for GPUs)",
    "cpu": "2×256, batch 256, 30 CPU-minutes per run for every method (time budget)",
    "cpu-steps": "the cpu sizes with fixed step counts (the budget of docs/results/table1-quick)",
    "demo": "the cpu networks with fewer steps (`tdsg demo`)",
    "tiny": "toy sizes for tests (numbers are meaningless)",
}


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
    minutes: float | None = None  # a time budget for the whole run (CPU-minutes); None: the step counts
    fast: bool = True  # compiled fast update (updates.make_update); tiny: off (compiling outlasts its steps)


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
    # CPU with step counts: see the module docstring for the measurements behind these sizes.
    "cpu-steps": Scale(
        hidden=(256, 256),
        batch_size=256,
        psi_steps=20_000,
        vae_steps=10_000,
        rl_steps=15_000,
        flat_steps=60_000,
        log_every=500,
        checkpoint_every=5_000,
    ),
    # `tdsg demo`: the cpu networks with fewer steps, so collection + training + evaluation + the
    # closed loop fit in 25 minutes on 2 cores (pointmaze-medium, 500k transitions). Measured with one
    # torch thread at load ~2: ψ ~97 steps/s, VAE ~115, policies ~37. A first demo run with ψ 10k /
    # VAE 4k / RL 8k steps on 300k transitions solved 2 of the 5 tasks; ψ quality is what the cpu
    # preset's longer ψ stage buys, so the demo keeps its ψ length and trims the RL stage.
    "demo": Scale(
        hidden=(256, 256),
        batch_size=256,
        psi_steps=20_000,
        vae_steps=5_000,
        rl_steps=10_000,
        flat_steps=20_000,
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
        fast=False,
    ),
}
# CPU, equal compute: every method gets the same 30 CPU-minutes (TDSG split over its stages by
# agents/tdsg.py's TIME_SHARES). 30 ≥ the 28 core-minutes HIQL's 60k steps took in table1-quick,
# so no method gets less than it had there. The step counts become caps (time_budget.TIME_STEP_CAP).
SCALES["cpu"] = dataclasses.replace(SCALES["cpu-steps"], minutes=30.0)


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


def family(env: str) -> str:
    """'pointmaze-medium' -> 'pointmaze'; a camera env's maze family: 'visual-antmaze-large' -> 'antmaze'
    (the prefix is envs.registry.VISUAL_PREFIX, not imported: that package builds MuJoCo models)."""
    return env.removeprefix("visual-").split("-", 1)[0]


def env_hparams(env: str) -> EnvHParams:
    """Hyperparameters for an environment name like 'pointmaze-medium' or 'antmaze-large'."""
    name = family(env)
    if name in ("pointmaze", "antmaze"):
        return _NAVIGATION
    if name == "kitchen":
        return _KITCHEN
    raise ValueError(
        f"no hyperparameters for environment '{env}' (known families: pointmaze, antmaze, kitchen)"
    )


def legged_defaults(preset: str, env: str) -> bool:
    """True where the agents default to torso-frame (nn.body_frame) inputs: the ant, on every preset
    but "paper", which stays the paper's recipe. On world-frame inputs the ant's low levels did not
    learn to walk (docs/results/antmaze-diagnosis)."""
    return family(env) == "antmaze" and preset != "paper"


def scale(preset: str) -> Scale:
    if preset not in SCALES:
        raise ValueError(f"unknown preset '{preset}' (expected one of {', '.join(PRESETS)})")
    return SCALES[preset]
