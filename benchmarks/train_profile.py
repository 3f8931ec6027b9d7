"""Per-step profile of every gradient stage, and this tree against another checkout, per CPU-second.

Used by benchmarks/train.py (`--profile`, `--compare TREE`); it can also run as the worker process
of a comparison (`python benchmarks/train_profile.py --worker TREE`, driven over stdin/stdout).

Profile: one process builds each method's stages twice (reference path `fast=False` and the
preset's default, the compiled path) and times every step's phases with the process's CPU clock:
sampling (`stage.sample()`), forward (the loss), backward (the gradients), sync (the data-parallel
all-reduce; absent in one process), optimizer (Adam), targets (soft updates), and readback (the
host read of the logged values, which the trainer does once per `log_every` steps; shown per
read). The phases come from the update's `mark` hook (tdsg_learning.training.updates); an update
without it (an older tree, TDSG's actor-EMA wrapper) is timed as one "update" phase. FLOPs per
step are counted once with torch's FlopCounterMode on the reference path (matrix products only:
what the GEMMs must do), and GFLOP/s = FLOPs / CPU seconds of the whole step.

Compare: one worker process per tree, each importing its own tree's `tdsg_learning` (checked by
path), the same dataset file, seed and config. Workers run alternately, never together (the idle
one blocks on its pipe), in `rounds` paired trials whose order flips every round; each trial
counts steps per CPU-second of its own process, so other jobs on the machine slow the wall clock
but not the figure (except through shared caches and SMT siblings: the load average is printed).
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

PHASES = ("sample", "forward", "backward", "sync", "optimizer", "targets", "update")


def load_average() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def _gc_dataset(arrays: dict[str, np.ndarray], device: str) -> Any:
    from tdsg_learning.data.sampling import GCDataset

    return GCDataset(arrays["observations"], arrays["actions"], arrays["terminals"], device=device, seed=0)


class StageRunner:
    """One method's gradient stages on one path, built as benchmarks/train.py builds them."""

    def __init__(
        self,
        method: str,
        preset: str,
        env: str,
        arrays: dict[str, np.ndarray],
        fast: bool | None,
        device: str,
    ) -> None:
        from tdsg_learning.agents import agent_module

        agent = agent_module(method)
        cfg = agent.config_for(preset, env)
        if fast is not None:
            cfg = dataclasses.replace(cfg, fast=fast)
        self.cfg = cfg
        torch.manual_seed(0)
        self.data = _gc_dataset(arrays, device)
        nets = agent.build_networks(cfg, self.data.obs_dim, self.data.act_dim)
        self.stages = agent.stages(cfg, self.data, {k: v.to(device) for k, v in nets.items()})
        self.next_stage = 0  # one-shot stages run in order, once, as the trainer runs them

    def gradient_stages(self) -> list[str]:
        return [s.name for s in self.stages if s.steps > 0]

    def stage(self, name: str) -> Any:
        """The gradient stage `name`, after running every one-shot stage before it."""
        for i, s in enumerate(self.stages):
            if i >= self.next_stage and s.steps == 0:
                s.run()
                self.next_stage = i + 1
            if s.name == name:
                self.next_stage = max(self.next_stage, i + 1)
                return s
        raise KeyError(name)


def _takes_mark(update: Any) -> bool:
    try:
        return "mark" in inspect.signature(update).parameters
    except (TypeError, ValueError):
        return False


def step_flops(runner: StageRunner, name: str) -> int:
    """Matrix-product FLOPs of one step of stage `name` (forward + backward), on a reference update."""
    from torch.utils.flop_counter import FlopCounterMode

    stage = runner.stage(name)
    batch = stage.sample()
    update = stage.update
    counter = FlopCounterMode(display=False)
    with counter:
        if hasattr(update, "loss_and_grads"):
            update.loss_and_grads(batch)
        else:  # a wrapped update: count the whole step (Adam adds no matrix products)
            update(batch)
    return int(counter.get_total_flops())


class Timer:
    """Per-phase CPU seconds of this process, accumulated over steps."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self.last = time.process_time()

    def start(self) -> None:
        self.last = time.process_time()

    def mark(self, phase: str) -> None:
        now = time.process_time()
        self.totals[phase] = self.totals.get(phase, 0.0) + now - self.last
        self.last = now


def timed_steps(stage: Any, steps: int, phases: bool) -> tuple[dict[str, float], float, float]:
    """Run `steps` steps; returns (CPU seconds per phase, CPU seconds, wall seconds) in all."""
    timer = Timer()
    marked = phases and _takes_mark(stage.update)
    info: dict = {}
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        timer.start()
        batch = stage.sample()
        timer.mark("sample")
        if marked:
            info = stage.update(batch, mark=timer.mark)
        else:
            info = stage.update(batch)
            timer.mark("update")
    if info:
        float(next(iter(info.values())))  # a CUDA device would need this before the clock stops
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return timer.totals, cpu, wall


def readback_ms(stage: Any) -> float:
    """CPU milliseconds of reading every logged value of one step back to the host (the trainer
    does it once per log_every steps)."""
    info = stage.update(stage.sample())
    reps = 20
    c0 = time.process_time()
    for _ in range(reps):
        {k: float(v) for k, v in info.items()}
    return 1000 * (time.process_time() - c0) / reps


# -- the profile (one process, this tree) ------------------------------------------------------------


def profile(
    methods: list[str],
    preset: str,
    env: str,
    arrays: dict[str, np.ndarray],
    steps: int,
    warmup: int,
    device: str,
) -> dict[str, Any]:
    """Per method, stage and path: CPU ms per step of each phase, steps per CPU-second, GFLOP/s."""
    out: dict[str, Any] = {}
    for method in methods:
        paths = {"reference": StageRunner(method, preset, env, arrays, False, device)}
        paths["fast"] = StageRunner(method, preset, env, arrays, None, device)
        if not paths["fast"].cfg.fast:
            del paths["fast"]  # the preset's default is the reference path (tiny)
        for name in paths["reference"].gradient_stages():
            flops = step_flops(paths["reference"], name)
            res: dict[str, Any] = {"gflop_per_step": round(flops / 1e9, 4)}
            for path, runner in paths.items():
                stage = runner.stage(name)
                c0 = time.process_time()
                stage.update(stage.sample())  # the compiled path compiles here
                first = time.process_time() - c0
                for _ in range(warmup):
                    stage.update(stage.sample())
                totals, cpu, _ = timed_steps(stage, steps, phases=True)
                ms = {k: round(1000 * v / steps, 3) for k, v in totals.items()}
                rate = steps / max(cpu, 1e-9)
                res[path] = {
                    "ms_per_step": round(1000 * cpu / steps, 3),
                    "phases_ms": ms,
                    "steps_per_cpu_s": round(rate, 2),
                    "gflops": round(flops * rate / 1e9, 1),
                    "first_step_cpu_s": round(first, 2),
                    "readback_ms_per_log": round(readback_ms(stage), 3),
                }
            out[f"{method}/{name}"] = res
            print(format_profile_row(f"{method}/{name}", res), flush=True)
    return out


def format_profile_row(key: str, res: dict[str, Any]) -> str:
    lines = [f"{key}: {res['gflop_per_step']:.3f} GFLOP/step (matrix products)"]
    for path in ("reference", "fast"):
        if path not in res:
            continue
        r = res[path]
        ph = ", ".join(f"{k} {v:.3f}" for k, v in r["phases_ms"].items())
        lines.append(
            f"  {path:9s} {r['ms_per_step']:8.3f} ms/step = {ph}; {r['steps_per_cpu_s']:.1f} steps/CPU-s, "
            f"{r['gflops']:.1f} GFLOP/s; readback {r['readback_ms_per_log']:.3f} ms per log"
        )
    return "\n".join(lines)


def profile_markdown(result: dict[str, Any], header: str) -> str:
    """The profile as a markdown table (docs/performance/profile.md)."""
    rows = [
        header,
        "",
        "CPU milliseconds per step of each phase (process CPU clock, one torch thread); GFLOP/s counts the",
        "matrix products of forward + backward (FlopCounterMode) over the whole step's CPU time.",
        "",
        "| method/stage | path | sample | forward | backward | optimizer | targets | step ms | steps/CPU-s "
        "| GFLOP/step | GFLOP/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, res in result.items():
        for path in ("reference", "fast"):
            if path not in res:
                continue
            r = res[path]
            ph = r["phases_ms"]
            cells = [
                f"{ph[p]:.3f}" if p in ph else ""
                for p in ("sample", "forward", "backward", "optimizer", "targets")
            ]
            if "update" in ph:  # an update without phases: its whole time under forward
                cells[1] = f"{ph['update']:.3f} (whole update)"
            rows.append(
                f"| {key} | {path} | {' | '.join(cells)} | {r['ms_per_step']:.3f} "
                f"| {r['steps_per_cpu_s']:.1f} | {res['gflop_per_step']:.3f} | {r['gflops']:.1f} |"
            )
    return "\n".join(rows) + "\n"


# -- the comparison (one worker process per tree) --------------------------------------------------


def worker(tree: str) -> int:
    """Serve one tree: JSON commands on stdin, one JSON answer per line on stdout."""
    sys.path.insert(0, str(Path(tree).resolve()))
    import tdsg_learning

    where = Path(tdsg_learning.__file__).resolve()
    if not where.is_relative_to(Path(tree).resolve()):
        print(json.dumps({"error": f"tdsg_learning imported from {where}, not from {tree}"}), flush=True)
        return 1
    torch.set_num_threads(1)
    runner: StageRunner | None = None
    stage: Any = None
    out = sys.stdout
    sys.stdout = sys.stderr  # library prints must not corrupt the answers
    for line in sys.stdin:
        cmd = json.loads(line)
        ans: dict[str, Any] = {}
        if cmd["cmd"] == "build":
            z = np.load(cmd["data"])
            arrays = {k: z[k] for k in ("observations", "actions", "terminals")}
            runner = StageRunner(cmd["method"], cmd["preset"], cmd["env"], arrays, None, cmd["device"])
            ref = StageRunner(cmd["method"], cmd["preset"], cmd["env"], arrays, False, cmd["device"])
            ans = {
                "stages": runner.gradient_stages(),
                "flops": {n: step_flops(ref, n) for n in ref.gradient_stages()},
                "fast": bool(getattr(runner.cfg, "fast", False)),
                "file": str(where),
            }
        elif cmd["cmd"] == "stage":
            assert runner is not None
            stage = runner.stage(cmd["name"])
            c0 = time.process_time()
            stage.update(stage.sample())
            first = time.process_time() - c0
            for _ in range(cmd["warmup"]):
                stage.update(stage.sample())
            ans = {"first_step_cpu_s": first}
        elif cmd["cmd"] == "run":
            totals, cpu, wall = timed_steps(stage, cmd["steps"], phases=True)
            ans = {"cpu": cpu, "wall": wall, "phases": totals}
        elif cmd["cmd"] == "quit":
            break
        out.write(json.dumps(ans) + "\n")
        out.flush()
    return 0


class Worker:
    def __init__(self, tree: Path) -> None:
        self.tree = tree
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--worker", str(tree)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=str(tree),
        )

    def ask(self, **cmd: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker for {self.tree} exited (code {self.proc.wait()})")
        ans = json.loads(line)
        if "error" in ans:
            raise RuntimeError(ans["error"])
        return ans

    def close(self) -> None:
        try:
            self.ask(cmd="quit")
        except (RuntimeError, BrokenPipeError, ValueError):
            pass
        self.proc.wait(timeout=30)


def compare(
    base_tree: Path,
    methods: list[str],
    preset: str,
    env: str,
    data_file: Path,
    steps: int,
    warmup: int,
    rounds: int,
    device: str,
) -> dict[str, Any]:
    """This tree against `base_tree`, per method and gradient stage: steps per CPU-second of each
    (median of paired trials), their ratio (median and range over the pairs) and GFLOP/s."""
    this_tree = Path(__file__).resolve().parents[1]
    out: dict[str, Any] = {}
    for method in methods:
        ws = {"new": Worker(this_tree), "old": Worker(base_tree)}
        try:
            ask = dict(cmd="build", method=method, preset=preset, env=env, data=str(data_file), device=device)
            built = {k: w.ask(**ask) for k, w in ws.items()}
            for name in built["new"]["stages"]:
                if name not in built["old"]["stages"]:
                    continue
                first = {
                    k: w.ask(cmd="stage", name=name, warmup=warmup)["first_step_cpu_s"] for k, w in ws.items()
                }
                rates: dict[str, list[float]] = {"new": [], "old": []}
                phases: dict[str, dict[str, float]] = {"new": {}, "old": {}}
                load0 = load_average()
                for r in range(rounds):
                    order = ("old", "new") if r % 2 == 0 else ("new", "old")
                    for k in order:
                        a = ws[k].ask(cmd="run", steps=steps)
                        rates[k].append(steps / max(a["cpu"], 1e-9))
                        for p, v in a["phases"].items():
                            phases[k][p] = phases[k].get(p, 0.0) + v
                ratios = [n / o for n, o in zip(rates["new"], rates["old"], strict=True)]
                res: dict[str, Any] = {"load_before": load0, "load_after": load_average(), "rounds": rounds}
                for k in ("old", "new"):
                    flops = built[k]["flops"][name]
                    med = float(np.median(rates[k]))
                    res[k] = {
                        "steps_per_cpu_s": round(med, 2),
                        "trials": [round(x, 2) for x in rates[k]],
                        "gflop_per_step": round(flops / 1e9, 4),
                        "gflops": round(flops * med / 1e9, 1),
                        "phases_ms": {p: round(1000 * v / (steps * rounds), 3) for p, v in phases[k].items()},
                        "first_step_cpu_s": round(first[k], 2),
                        "fast": built[k]["fast"],
                    }
                res["ratio"] = round(float(np.median(ratios)), 3)
                res["ratio_range"] = [round(min(ratios), 3), round(max(ratios), 3)]
                out[f"{method}/{name}"] = res
                print(format_compare_row(f"{method}/{name}", res), flush=True)
        finally:
            for w in ws.values():
                w.close()
    return out


def format_compare_row(key: str, r: dict[str, Any]) -> str:
    o, n = r["old"], r["new"]
    return (
        f"{key:18s} old {o['steps_per_cpu_s']:7.1f} steps/CPU-s ({o['gflops']:.1f} GFLOP/s), "
        f"new {n['steps_per_cpu_s']:7.1f} ({n['gflops']:.1f} GFLOP/s; {n['gflop_per_step']:.3f} GFLOP/step), "
        f"ratio {r['ratio']:.2f} [{r['ratio_range'][0]:.2f}-{r['ratio_range'][1]:.2f}] "
        f"over {r['rounds']} pairs; load {r['load_before']} -> {r['load_after']}"
    )


def import_check() -> None:
    """Fail early, in the parent, if this tree's package cannot be imported."""
    importlib.import_module("tdsg_learning.training.trainer")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        sys.exit(worker(sys.argv[2]))
    print("usage: benchmarks/train.py --profile | --compare TREE (this file is their worker)")
    sys.exit(2)
