"""Data-parallel training (tdsg_learning.training.distributed) on CPU: gloo, 2 processes.

- The gradients every rank applies after the all-reduce equal the single-process gradients of the
  two ranks' batches put together, for each gradient stage of TDSG (ψ, VAE, policies; the eager
  reference path, the hook inside the real update) and of HIQL, and for GCBC on the compiled fast
  path (fp32). Tolerance (fp32): each tensor rtol 1e-4 plus atol 1e-6 × the stage's largest
  gradient entry, the whole gradient's relative error ≤ 2e-6 (measured ≤ 3e-7: only the order of
  the float sums differs). Both ranks apply bit-identical gradients from the same weights.
- A 2-process tiny run stopped at arbitrary steps and resumed ends bit-identical to a straight
  2-process run (weights and metrics.csv); a time-budgeted 2-process run stops on every rank
  together; a world size that differs on resume is refused (one line, exit 2), as is --ddp
  without torchrun. One rank (`DistContext` of world size 1) is exactly the single-process run.
- Slow: `torchrun --nproc-per-node 2 -m tdsg_ros.cli train`, SIGKILLed (torchrun and its
  workers) after its first checkpoint, resumes with --resume to the uninterrupted run's weights.
"""

from __future__ import annotations

import copy
import csv
import importlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file
from tdsg_fixtures import maze_dataset

from tdsg_learning.agents import tdsg
from tdsg_learning.data import dataset as dataset_lib
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import distributed, trainer, updates
from tdsg_ros.cli import main as cli_main

ENV = "pointmaze-umaze"
TDSG_TINY = dict(subgoal_distance=4.0, subgoal_window=2.0, anchor_delta=2.0)
# (method, fast path): TDSG and HIQL on the eager reference path, GCBC on the compiled one.
GRAD_CASES = (("tdsg", False), ("hiql", False), ("gcbc", True))
OPTS = dict(log_every=25, checkpoint_every=40, progress=False, tensorboard=False)
WORLD = 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _join(rank: int, world: int, port: int) -> distributed.DistContext:
    """What torchrun gives a worker: the environment, then the same init as `tdsg train`."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)
    return distributed.init_from_env("cpu", timeout_s=300)


def _run_ranks(fn, *args, world: int = WORLD, timeout: float = 420) -> None:
    """fn(rank, world, port, *args) in `world` spawned processes; fails on any error or a hang."""
    ctx = mp.start_processes(fn, args=(world, _free_port(), *args), nprocs=world, join=False,
                             start_method="spawn")  # fmt: skip
    deadline = time.monotonic() + timeout
    try:
        while not ctx.join(timeout=1):
            assert time.monotonic() < deadline, f"ranks still running after {timeout} s"
    finally:
        for p in ctx.processes:
            if p.is_alive():
                p.kill()


# -- (a) gradients after the all-reduce = the combined batch's -----------------------------------------


def _build(method: str, data, rank: int, fast: bool):
    agent = importlib.import_module(f"tdsg_learning.agents.{method}")
    extra = dict(TDSG_TINY) if method == "tdsg" else {}
    path = dict(fast=True, bf16_matmul=False) if fast else dict(fast=False)
    cfg = agent.config_for("tiny", ENV, **extra, **path)
    torch.manual_seed(0)
    gc = GCDataset(data.observations, data.actions, data.terminals, seed=distributed.sampler_seed(0, rank))
    nets = agent.build_networks(cfg, gc.obs_dim, gc.act_dim)
    return agent.stages(cfg, gc, nets), nets


def _grad_worker(rank: int, world: int, port: int, out: Path) -> None:
    ctx = _join(rank, world, port)
    data = maze_dataset(ENV, trajectories=12, steps=150, seed=0)
    found = {}
    before_sync = updates.set_gradient_sync(ctx.allreduce_mean)  # what trainer.train installs
    try:
        for method, fast in GRAD_CASES:
            stages, nets = _build(method, data, rank, fast)
            for stage in stages:
                if stage.steps == 0:
                    stage.run()  # h, subgoal table, anchors: from the (identical) trained ψ
                    continue
                weights = {k: copy.deepcopy(v.state_dict()) for k, v in nets.items()}
                batch = stage.sample()
                if fast:
                    _, grads = stage.update.step_grads(batch)  # what the compiled update applies
                else:
                    stage.update(batch)  # the real step: backward, all-reduce of .grad, Adam
                    grads = [p.grad for p in stage.update.params]
                found[f"{method}/{stage.name}"] = {
                    "weights": weights,
                    "batch": batch,
                    "grads": [None if g is None else g.detach().clone() for g in grads],
                }
    finally:
        updates.set_gradient_sync(before_sync)
    torch.save(found, out / f"rank{rank}.pt")
    distributed.close(ctx)


def _flat(grads) -> torch.Tensor:
    return torch.cat([g.flatten() for g in grads if g is not None])


def test_allreduced_gradients_equal_the_combined_batch(tmp_path, one_torch_thread):
    _run_ranks(_grad_worker, tmp_path)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(WORLD)]
    data = maze_dataset(ENV, trajectories=12, steps=150, seed=0)
    seen, errors = [], {}
    for method, fast in GRAD_CASES:
        stages, nets = _build(method, data, 0, fast)
        for stage in stages:
            if stage.steps == 0:
                continue
            key = f"{method}/{stage.name}"
            a, b = ranks[0][key], ranks[1][key]
            seen.append(key)
            for name in a["weights"]:  # the same weights on both ranks before the step
                for p in a["weights"][name]:
                    assert torch.equal(a["weights"][name][p], b["weights"][name][p]), (key, name, p)
            first = next(iter(a["batch"]))
            assert not torch.equal(a["batch"][first], b["batch"][first]), f"{key}: ranks drew the same batch"
            for ga, gb in zip(a["grads"], b["grads"], strict=True):  # the same averaged gradient
                assert (ga is None) == (gb is None) and (ga is None or torch.equal(ga, gb)), key
            for name, net in nets.items():
                net.load_state_dict(a["weights"][name])
            combined = {k: torch.cat([a["batch"][k], b["batch"][k]]) for k in a["batch"]}
            _, _, ref = stage.update.loss_and_grads(combined)  # one process, both batches
            scale = max(float(g.abs().max()) for g in ref if g is not None)
            for g, r in zip(a["grads"], ref, strict=True):
                assert (g is None) == (r is None), key
                if r is not None:
                    torch.testing.assert_close(
                        g, r, rtol=1e-4, atol=1e-6 * scale, msg=lambda m, k=key: f"{k}: {m}"
                    )
            errors[key] = float((_flat(a["grads"]) - _flat(ref)).norm() / _flat(ref).norm())
            assert errors[key] <= 2e-6, (key, errors[key])
    assert seen == ["tdsg/psi", "tdsg/vae", "tdsg/policies", "hiql/hiql", "gcbc/actor"]
    print("relative gradient error per stage:", {k: f"{v:.1e}" for k, v in errors.items()})


# -- (b) resume under DDP = a straight DDP run; budgets; world size -----------------------------------


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "umaze.npz"
    dataset_lib.save(maze_dataset(ENV, trajectories=8, steps=150, seed=1), path)
    return path


def _tdsg_config():
    return tdsg.config_for("tiny", ENV, anchor_delta=3.0)


# (run name, resume, stop_after, time budget): a straight run; the same run stopped inside ψ (between
# checkpoints), across the VAE, inside the policies, then finished; a run left stopped (for the
# world-size checks); a wall-clock budget that rank 0's clock ends.
PLAN = [
    ("straight", False, None, None),
    ("resumed", False, 130, None),
    ("resumed", True, 170, None),
    ("resumed", True, 77, None),
    ("resumed", True, None, None),
    ("stopped", False, 130, None),
    ("budget", False, None, (0.1, "wall")),
]


def _train_worker(rank: int, world: int, port: int, out: Path, data_file: Path) -> None:
    ctx = _join(rank, world, port)
    data = dataset_lib.load(data_file)
    for name, resume, stop, budget in PLAN:
        trainer.train(out / name, tdsg, _tdsg_config(), data, ENV, "tiny", resume=resume,
                      options=trainer.TrainOptions(**OPTS, stop_after=stop), dist=ctx,
                      budget=trainer.TimeBudget(*budget) if budget else None)  # fmt: skip
    distributed.close(ctx)


def _metric_rows(run: Path) -> list[tuple]:
    with open(run / "metrics.csv", newline="") as f:
        rows = csv.DictReader(f)  # (anchor selection's "seconds" is a wall-clock figure)
        return [
            (r["stage"], r["step"], r["global_step"], r["name"], r["value"])
            for r in rows
            if r["name"] != "seconds"
        ]


def _same_weights(a: Path, b: Path) -> None:
    wa, wb = load_file(str(a / "weights.safetensors")), load_file(str(b / "weights.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_ddp_resume_equals_straight_run_and_checks_world_size(data_file, tmp_path, capsys):
    _run_ranks(_train_worker, tmp_path, data_file)
    straight, resumed, stopped = tmp_path / "straight", tmp_path / "resumed", tmp_path / "stopped"
    _same_weights(straight, resumed)
    assert _metric_rows(straight) == _metric_rows(resumed)  # rank 0's rows only, once each
    record = json.loads((straight / "config.json").read_text())
    assert record["distributed"] == {"world_size": 2, "backend": "gloo"}
    ckpt = torch.load(stopped / "checkpoints" / "latest.pt", weights_only=True)
    assert ckpt["world_size"] == 2 and len(ckpt["data_rng_ranks"]) == 2
    assert not torch.equal(ckpt["data_rng_ranks"][0], ckpt["data_rng_ranks"][1])
    assert torch.equal(ckpt["data_rng_ranks"][0], ckpt["data_rng"])
    # The time budget: every rank left each stage at rank 0's step, and the run finished.
    summary = json.loads((tmp_path / "budget" / "stages.json").read_text())
    assert (tmp_path / "budget" / "weights.safetensors").exists()
    assert all(summary[s]["steps"] > 0 for s in ("psi", "vae", "policies"))
    assert summary["budget"]["used_s"] <= 0.1 * 60 + 5
    # One process cannot resume a 2-process run (its other rank's batches would be lost).
    o = trainer.TrainOptions(**OPTS)
    data = dataset_lib.load(data_file)
    with pytest.raises(ValueError, match=r"trained by 2 process\(es\), this run has 1"):
        trainer.train(stopped, tdsg, _tdsg_config(), data, ENV, "tiny", resume=True, options=o)
    capsys.readouterr()
    args = ["train", "--dataset", str(data_file), "--env", ENV, "--preset", "tiny", "--out", str(stopped),
            "--set", "anchor_delta=3", "--no-progress", "--resume"]  # fmt: skip
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained by 2 process(es)" in err[0] and "torchrun --nproc-per-node 2" in err[0]


def test_ddp_flag_without_torchrun_is_one_line(data_file, tmp_path, capsys, monkeypatch):
    for var in (*distributed.ENV_VARS, "LOCAL_RANK"):
        monkeypatch.delenv(var, raising=False)
    args = ["train", "--dataset", str(data_file), "--env", ENV, "--preset", "tiny",
            "--out", str(tmp_path / "r"), "--ddp"]  # fmt: skip
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "RANK" in err[0] and "torchrun --nproc-per-node" in err[0]
    assert not (tmp_path / "r").exists()


def test_one_rank_is_the_single_process_run(data_file, tmp_path, one_torch_thread):
    data = dataset_lib.load(data_file)
    cfg = tdsg.config_for("tiny", ENV, anchor_delta=3.0, psi_steps=80, vae_steps=40, rl_steps=60)
    one = distributed.DistContext(rank=0, world_size=1, local_rank=0, backend="gloo", device="cpu")
    plain = trainer.train(
        tmp_path / "plain", tdsg, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS)
    )
    b = tmp_path / "one"
    trainer.train(
        b, tdsg, cfg, data, ENV, "tiny", dist=one, options=trainer.TrainOptions(**OPTS, stop_after=70)
    )
    trainer.train(b, tdsg, cfg, data, ENV, "tiny", resume=True, options=trainer.TrainOptions(**OPTS))
    _same_weights(plain, b)
    assert _metric_rows(plain) == _metric_rows(b)
    assert "distributed" not in json.loads((b / "config.json").read_text())


def test_sampler_seeds_differ_per_rank_in_32_bits():
    seeds = [distributed.sampler_seed(0, r) for r in range(8)]
    assert seeds[0] == 0 and len(set(seeds)) == 8 and all(0 <= s < 2**32 for s in seeds)


# -- (b, slow) torchrun, SIGKILL, --resume ------------------------------------------------------------


def _descendants(pid: int) -> list[int]:
    """Every process below `pid` (torchrun starts its workers in sessions of their own)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


@pytest.mark.slow
def test_torchrun_killed_after_a_checkpoint_resumes_to_the_straight_run(data_file, tmp_path):
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                "-m", "tdsg_ros.cli", "train"]  # fmt: skip
    args = ["--dataset", str(data_file), "--env", ENV, "--preset", "tiny", "--no-progress", "--threads", "1",
            "--set", "psi_steps=1500", "--set", "anchor_delta=3"]  # fmt: skip
    straight = tmp_path / "straight"
    subprocess.run([*torchrun, *args, "--out", str(straight)], check=True, capture_output=True, timeout=400)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([*torchrun, *args, "--out", str(killed)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    ckpt = killed / "checkpoints" / "latest.pt"
    deadline = time.monotonic() + 300
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    for pid in [proc.pid, *_descendants(proc.pid)]:  # the whole launch at once, as a crash would
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()
    assert ckpt.exists() and not (killed / "weights.safetensors").exists()
    step = torch.load(ckpt, weights_only=True)["step"]
    # A different process count is refused by the worker in one line, exit 2 (torchrun reports it).
    one = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "1",
           "-m", "tdsg_ros.cli", "train"]  # fmt: skip
    bad = subprocess.run([*one, *args, "--out", str(killed), "--resume"], capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert bad.returncode != 0
    lines = [ln for ln in bad.stderr.splitlines() if ln.startswith("tdsg train")]
    assert len(lines) == 1 and "trained by 2 process(es), this run has 1" in lines[0], bad.stderr[-2000:]
    assert "exitcode: 2" in bad.stderr or "exitcode : 2" in bad.stderr or "exit code: 2" in bad.stderr
    subprocess.run([*torchrun, *args, "--out", str(killed), "--resume"], check=True, capture_output=True,
                   timeout=400)  # fmt: skip
    _same_weights(straight, killed)
    assert 0 < step < 1500  # killed inside ψ, after its first checkpoint
