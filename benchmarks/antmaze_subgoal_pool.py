"""Where TDSG's torso-frame low level gets its subgoal state: the nearest anchor, or a state at the
distance it was trained on (issue 28; the deployment setting `ego_pool` of agents/tdsg.py).

    .venv/bin/python benchmarks/antmaze_subgoal_pool.py \\
        --run pilot=runs/pilot/tdsg-quiet-ego-cap:data/am-n004.npz \\
        --out docs/results/antmaze-subgoal-pool

With `low_inputs: ego_subgoal` the low level walks toward a subgoal *state*. Trained, that state is
the TD-aware subgoal, (d − w, d + w) = (10, 20) TD units ahead. Deployed with ego_pool="anchors", it
is the anchor nearest π^h's subgoal; anchors lie δ = 20 apart, so that anchor is often the one the
body stands at, or one behind it. ego_pool="window" takes, from a bank of 16,384 dataset states, the
one nearest π^h's subgoal among those (10, 20) from the body. The same weights are evaluated both
ways (`tdsg eval --set ego_pool=...`), on the suite (5 × 20) and 200 random pairs, at one
evaluation seed. Each run is NAME=RUN_DIR:DATASET; RUN_DIR may be a bench snapshot. A run trained
before runs wrote their bank gets one from DATASET (`tdsg.add_subgoal_bank`). Resumable: finished
evaluations are kept.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
POOLS = ("anchors", "window")
TASKS = (("suite", 20), ("random", 200))  # (task set, episodes per task / pairs)


def ensure_bank(run: Path, dataset: Path) -> None:
    from tdsg_learning.agents import tdsg

    if not (run / tdsg.SUBGOAL_BANK).exists():
        with np.load(dataset, allow_pickle=False) as z:
            print(f"wrote {tdsg.add_subgoal_bank(run, z['observations'])}")


def pick_distances(run: Path, dataset: Path, n: int = 4000) -> dict:
    """How far from the body each pool's subgoal state lies, in TD units, against the training window
    (d − w, d + w): dataset states s with goals 100-500 rows later, rows beyond d only (direct_goal
    takes the goal itself within d)."""
    import torch

    from tdsg_learning import agents
    from tdsg_learning.agents.tdsg_losses import nearest_rows

    pol = agents.load_policy(run)  # both pools are asked of one policy: neither reads ego_pool
    with np.load(dataset, allow_pickle=False) as z:
        obs = z["observations"]
    rng = np.random.default_rng(1)
    idx = rng.choice(len(obs) - 600, n, replace=False)
    s = torch.as_tensor(obs[idx], dtype=torch.float32)
    g = torch.as_tensor(obs[idx + rng.integers(100, 500, size=n)], dtype=torch.float32)
    cfg = pol.config
    lo, hi = cfg.subgoal_distance - cfg.subgoal_window, cfg.subgoal_distance + cfg.subgoal_window
    with torch.inference_mode():
        h_t, h_hat, near = pol._subgoal_h(s, g)
        far = ~near.squeeze(1)
        picks = {
            "pi_h": h_hat,
            "anchors": pol._anchor_h[nearest_rows(h_hat, pol._anchor_h)],
            "window": pol.psi(pol._window_subgoal(h_t, h_hat)),
        }
    out: dict = {"states": int(far.sum()), "train_window": [lo, hi]}
    for name, h in picks.items():
        d = (h - h_t).norm(dim=-1)[far].numpy()
        inside = float(((d > lo) & (d < hi)).mean())
        out[name] = {"median": float(np.median(d)), "below": float((d <= lo).mean()), "inside": inside,
                     "above": float((d >= hi).mean())}  # fmt: skip
    return out


def evaluate(run: Path, pool: str, tasks: str, episodes: int, seed: int, out: Path) -> dict:
    if not out.exists():
        cmd = [sys.executable, "-m", "tdsg_ros.cli", "eval", str(run), "--tasks", tasks, "--episodes",
               str(episodes), "--seed", str(seed), "--workers", "1", "--no-render", "--no-figure",
               "--set", f'ego_pool="{pool}"', "--out", str(out)]  # fmt: skip
        subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads(out.read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", required=True, metavar="NAME=RUN_DIR:DATASET",
                   help="a TDSG ego_subgoal run and the dataset it trained on (repeatable)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="evaluation seed: reset noise and random pairs")
    p.add_argument("--pools", default=",".join(POOLS), help="comma-separated subset of anchors,window")
    p.add_argument("--tasks", default="suite,random", help="comma-separated subset of suite,random")
    p.add_argument("--table", default=None, help="table file name (default: table-seed<SEED>.md)")
    p.add_argument("--distances", action="store_true",
                   help="also write NAME-pick-distances.json: how far each pool's subgoal lies")  # fmt: skip
    p.add_argument("--out", default="docs/results/antmaze-subgoal-pool", help="where the JSON and table go")
    args = p.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows = [
        "| run | env | pool | suite (5 × 20) | falls | random (200 pairs) | falls |",
        "|---|---|---|---|---|---|---|",
    ]
    for spec in args.run:
        name, _, rest = spec.partition("=")
        run_s, _, data_s = rest.rpartition(":")
        if not name or not run_s or not data_s:
            p.error(f"--run {spec!r}: expected NAME=RUN_DIR:DATASET")
        run, dataset = Path(run_s).resolve(), Path(data_s).resolve()
        ensure_bank(run, dataset)
        if args.distances:
            dist = pick_distances(run, dataset)
            (out / f"{name}-pick-distances.json").write_text(json.dumps(dist, indent=1) + "\n")
            shares = ", ".join(f"{k} {v['inside']:.2f}" for k, v in dist.items() if isinstance(v, dict))
            print(f"{name}: share of subgoals at TD distance {dist['train_window']} from the body: {shares}")
        for pool in [x for x in POOLS if x in args.pools.split(",")]:
            cells, env = [], ""
            for tasks, n in TASKS:
                if tasks not in args.tasks.split(","):
                    cells += ["", ""]
                    continue
                r = evaluate(
                    run, pool, tasks, n, args.seed, out / f"{name}-{pool}-{tasks}-seed{args.seed}.json"
                )
                lo, hi = r["ci95"]
                env = r["env"]
                cells += [f"{100 * r['success']:.1f}% [{100 * lo:.0f}-{100 * hi:.0f}]", f"{r['falls']}"]
            rows.append(f"| {name} | {env} | {pool} | " + " | ".join(cells) + " |")
    table = out / (args.table or f"table-seed{args.seed}.md")
    table.write_text("\n".join(rows) + "\n")
    print("\n".join(rows))
    print(f"wrote {table}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
