"""Where the AntMaze expert's training time goes: arena steps, acting, SAC updates (eager / compiled).

    .venv/bin/python benchmarks/expert.py              # the default 2x256, batch 256, one thread
    .venv/bin/python benchmarks/expert.py --updates 300 --device cuda

Prints arena steps/s (MuJoCo alone), the policy's act latency (features + actor on one row), the
update time of the eager path (`fast=False`) and of the compiled one (the default; its first
update compiles, reported apart), and what they add up to: env steps/s of the training loop at
one update per step. Speed only, no learning. Figures move with the machine load: the script
prints the load average beside them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from tdsg_learning.expert import sac as S
from tdsg_learning.expert.arena import AntArena
from tdsg_learning.expert.features import features
from tdsg_learning.expert.replay import ReplayBuffer


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=200, help="timed updates per path")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    arena = AntArena()
    arena.reset(rng)
    t0 = time.perf_counter()
    for _ in range(2000):
        if arena.step(rng.uniform(-1, 1, 8))[2]:
            arena.reset(rng)
    env_ms = (time.perf_counter() - t0) / 2000 * 1e3
    cfg = S.SACConfig()
    rb = ReplayBuffer(20_000, 29, 8)
    for _ in range(10_000):
        rb.add(rng.normal(size=29), rng.uniform(-1, 1, 8), 1.0, rng.normal(size=29), False)
    print(f"load average {_load()}; {args.threads} thread(s), device {args.device}")
    print(f"arena step: {env_ms:.3f} ms ({1e3 / env_ms:,.0f} steps/s)")
    rows = {}
    for fast in (False, True):
        agent = S.SAC(S.SACConfig(fast=fast), 29, 8, device=args.device)
        obs = arena.observation()
        t0 = time.perf_counter()
        for _ in range(500):
            agent.act(features(obs, arena.direction))
        act_ms = (time.perf_counter() - t0) / 500 * 1e3
        t0 = time.perf_counter()
        agent.update(rb.sample(cfg.batch_size, rng))
        first = time.perf_counter() - t0
        for _ in range(10):
            agent.update(rb.sample(cfg.batch_size, rng))
        t0 = time.perf_counter()
        for _ in range(args.updates):
            agent.update(rb.sample(cfg.batch_size, rng))
        upd_ms = (time.perf_counter() - t0) / args.updates * 1e3
        rows[fast] = upd_ms
        loop = 1e3 / (env_ms + act_ms + upd_ms)
        name = "compiled" if fast else "eager"
        print(
            f"{name:8s}: act {act_ms:.3f} ms, update {upd_ms:.2f} ms (first update {first:.1f} s), "
            f"training loop ~{loop:.0f} env steps/s"
        )
    print(f"compiled / eager update speed: {rows[False] / rows[True]:.2f}x; load average {_load()}")


if __name__ == "__main__":
    main()
