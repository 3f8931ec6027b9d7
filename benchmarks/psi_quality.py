"""How good TDSG's ψ gets per CPU-second: its ranking of maze distances along a CPU-time budget.

Trains only TDSG's ψ stage (`agents.tdsg.stages(...)[0]`, the exact sample and update `tdsg
train` runs) on a dataset, single-threaded, for `--cpu-seconds` of this process's CPU time
(630 s is the ψ share, 35%, of the cpu preset's 30-minute budget; the default 60 s with no
--dataset, a small oracle dataset, is the quick check `make bench` runs). Every `--eval-every`
CPU-seconds (not counted in the budget) it ranks ψ's distance ‖ψ₀(s) − ψ₀(g)‖ against the BFS
cell distance over random free-cell pairs (`evaluation.diagnose.ranking_quality`: Spearman over
all pairs, over the nearer half and over the farther half). The farther half is what guides
TDSG to far goals: the large-stitch seed-1 run of docs/results/table1-equal-time failed with
far Spearman −0.18.

    .venv/bin/python benchmarks/psi_quality.py --dataset data/pointmaze-large-stitch.npz \\
        --env pointmaze-large --cpu-seconds 630 --eval-every 105 [--set lr=0.001] [--out FILE.json]

Prints one row per evaluation (CPU-s, steps, Spearman all / near / far) and the CPU it ran on.
`--summarize A.json B.json ... [--out table.md]` writes a markdown table of such files instead:
one row per file with its overrides, its last ranking and the steps it took to get there.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from tdsg_learning.util.hardware import hardware
from tdsg_ros.cli.train import add_set_argument  # `tdsg train --set`'s argument


def summarize(files: list[str]) -> str:
    """A markdown table of psi_quality JSON outputs: the last ranking of each, by file."""
    lines = [
        "| file | dataset | overrides | CPU-s | ψ steps | Spearman all | near | far | CPU |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f in files:
        r = json.loads(Path(f).read_text())
        last = r["rows"][-1]
        over = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "none (the cpu preset)"
        ranks = " | ".join(f"{last[k]:.3f}" for k in ("spearman", "spearman_near", "spearman_far"))
        data = Path(r["dataset"]).stem if r["dataset"] else "oracle data"
        cells = [f"`{Path(f).name}`", data, over, f"{last['cpu_s']:.0f}", str(last["steps"]), ranks, r["cpu"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default=None, help="dataset file (.npz; default: a small oracle dataset)")
    p.add_argument("--env", default="pointmaze-medium", help="its environment (pointmaze-medium)")
    p.add_argument("--preset", default="cpu", help="TDSG preset for the sizes (cpu)")
    add_set_argument(p, "override a TDSG config field (JSON value)")
    p.add_argument("--cpu-seconds", type=float, default=60.0, help="ψ's CPU budget (60; the cpu preset: 630)")
    p.add_argument("--eval-every", type=float, default=20.0, help="CPU-seconds between rankings (20)")
    p.add_argument("--pairs", type=int, default=2000, help="random free-cell pairs per ranking")
    p.add_argument("--seed", type=int, default=0, help="initial weights and batch sampling")
    p.add_argument("--out", default=None, help="also write the rows as JSON here (--summarize: the table)")
    p.add_argument("--summarize", nargs="+", default=None, metavar="JSON",
                   help="write a markdown table of earlier --out files instead of training")  # fmt: skip
    args = p.parse_args(argv)
    if args.summarize:
        table = summarize(args.summarize)
        if args.out:
            Path(args.out).write_text(table)
            print(f"wrote {args.out}")
        else:
            print(table, end="")
        return 0

    import numpy as np
    import torch

    from tdsg_learning.agents import tdsg
    from tdsg_learning.data import dataset as dataset_io
    from tdsg_learning.data.sampling import GCDataset
    from tdsg_learning.evaluation.diagnose import ranking_quality

    torch.set_num_threads(1)
    cfg = tdsg.config_for(args.preset, args.env, **dict(args.overrides))
    if args.dataset:
        ds = dataset_io.load(args.dataset)
    else:  # the test fixtures' oracle collector: 60 x 300 steps, a few seconds
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
        from tdsg_fixtures import maze_dataset

        ds = maze_dataset(args.env, trajectories=60, steps=300, seed=args.seed)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    data = GCDataset(ds.observations, ds.actions, ds.terminals, seed=args.seed)
    nets = tdsg.build_networks(cfg, data.obs_dim, data.act_dim)
    stage = tdsg.stages(cfg, data, nets)[0]
    assert stage.name == "psi" and stage.sample is not None and stage.update is not None
    psi = nets["psi"]

    def distance(s: np.ndarray, g: np.ndarray) -> np.ndarray:
        net = psi.member(0)
        with torch.inference_mode():
            hs = net(torch.as_tensor(s, dtype=torch.float32))
            hg = net(torch.as_tensor(g, dtype=torch.float32))
            return (hs - hg).norm(dim=-1).numpy()

    rows: list[dict[str, Any]] = []
    cpu = hardware()["cpu"]
    print(f"ψ quality: {args.dataset or 'oracle data'} on {args.env}, preset {args.preset}, overrides "
          f"{dict(args.overrides) or 'none'}, {args.cpu_seconds:.0f} CPU-s, CPU {cpu}")  # fmt: skip
    print(f"{'cpu_s':>7} {'steps':>7} {'all':>6} {'near':>6} {'far':>6}")
    spent, steps, next_eval = 0.0, 0, args.eval_every
    while True:
        t0 = time.process_time()
        while spent + (time.process_time() - t0) < min(next_eval, args.cpu_seconds):
            stage.update(stage.sample())
            steps += 1
        spent += time.process_time() - t0
        q = ranking_quality(distance, args.env, pairs=args.pairs, seed=0)
        row = {"cpu_s": round(spent, 1), "steps": steps, **{k: q[k] for k in
               ("spearman", "spearman_near", "spearman_far")}}  # fmt: skip
        rows.append(row)
        print(f"{row['cpu_s']:7.0f} {steps:7d} {q['spearman']:6.3f} {q['spearman_near']:6.3f} "
              f"{q['spearman_far']:6.3f}", flush=True)  # fmt: skip
        if spent >= args.cpu_seconds:
            break
        next_eval += args.eval_every
    if args.out:
        record = {"dataset": args.dataset, "env": args.env, "preset": args.preset,
                  "overrides": dict(args.overrides), "cpu_seconds": args.cpu_seconds, "seed": args.seed,
                  "cpu": cpu, "rows": rows}  # fmt: skip
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
