"""Online SAC training of the locomotion expert in the arena: checkpoints, exact resume, metrics.

`train(out, env, TrainConfig(...), SACConfig(...), ...)` runs env steps in `AntArena` (one policy
action and, after `update_after`, `updates_per_step` SAC updates per env step) until the run has
`steps` env steps, or until this call's time budget is spent. The run directory:

    OUT/config.json          what was trained (kind "tdsg-expert", body, env, feature layout, configs)
    OUT/weights.safetensors  actor + critics after the last step of the latest call (no pickle)
    OUT/status.json          steps done, finished, time and steps/s of every call
    OUT/checkpoints/latest.pt  everything a resume needs (atomic: temp file + rename)
    OUT/metrics.csv, OUT/tb/ long-format metrics and TensorBoard (`training.metrics.Metrics`)

Exact resume: the checkpoint holds the agent (networks, Adam states, its torch generator), the
replay buffer's filled rows, both numpy generators (env/exploration, replay sampling), the arena's
full MuJoCo integration state (`mj_getState`, warm start included) and the episode counters; a
checkpoint is also written wherever a call stops (budget or steps), so a chain of time-limited
calls ends with the same weights, bit for bit, as one uninterrupted run of the same `steps`
(on the same machine and torch build). SIGINT (Ctrl-C) or SIGTERM stops a call the same clean
way; SIGKILL (or a crash) leaves the last periodic checkpoint.

Warm start (`init_from`): a new run that starts from another expert directory's weights (actor,
critics, their targets = the critics) and last logged temperature, at that run's step count, with
an empty replay buffer and fresh Adam states. It is how training continues when the source's
checkpoint is gone (the replay buffer is ~100 MB and stays out of git; the weights are small and
can be committed): not bit-identical to an uninterrupted run, and recorded as such in config.json
(`init_from`). The policy acts from the first step; updates resume once the buffer again holds
`update_after` transitions.

`--minutes` is this call's budget (process CPU time or wall time), not the run's: training that
takes hours is a series of `--resume` calls, each stopping cleanly at its budget.

Long module: the loop, the state it checkpoints, and the three ways a run starts (fresh, exact
resume, warm start) read the same record and must agree on it, so they stay in one file.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdsg_learning.envs.registry import parse_name
from tdsg_learning.expert.arena import AntArena, ArenaConfig
from tdsg_learning.expert.features import FEATURE_DIM, FEATURES_VERSION, OBS_DIM, features
from tdsg_learning.expert.oracle import action_noise_std
from tdsg_learning.expert.replay import ReplayBuffer
from tdsg_learning.expert.sac import SAC, SACConfig
from tdsg_learning.training import rundir
from tdsg_learning.training.metrics import Metrics, to_floats
from tdsg_learning.util.atomic import write_json
from tdsg_learning.util.stop import StopRequest

KIND = "tdsg-expert"  # config.json["kind"] of an expert directory
FORMAT = 1
ACT_DIM = 8
CHECKPOINT = Path(rundir.CHECKPOINTS) / rundir.LATEST
STATUS = "status.json"
STAGE = "sac"  # the metrics' stage column


@dataclass
class TrainConfig:
    """The online loop around SAC (JSON-able)."""

    steps: int = 400_000  # env steps of the whole run (OGBench's ant expert: 400k)
    start_steps: int = 5000  # uniform random actions before the policy acts (exploration seed data)
    update_after: int = 5000  # env steps before the first update (the buffer needs some variety)
    updates_per_step: int = 1  # SAC updates per env step once updating
    log_every: int = 1000  # env steps between metric rows
    checkpoint_every: int = 20_000  # env steps between periodic checkpoints
    seed: int = 0  # initial weights, arena resets, exploration and replay sampling
    arena: ArenaConfig = field(default_factory=ArenaConfig)

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class Budget:
    """This call's time limit."""

    minutes: float
    clock: str = "cpu"  # "cpu": this process's CPU time (fair on a shared machine) or "wall"

    def __post_init__(self) -> None:
        if not self.minutes > 0:
            raise ValueError(f"--minutes {self.minutes}: must be > 0")
        if self.clock not in ("cpu", "wall"):
            raise ValueError(f"--clock {self.clock!r}: must be cpu or wall")

    def now(self) -> float:
        return time.process_time() if self.clock == "cpu" else time.perf_counter()


def check_env(env: str) -> str:
    """The body an env name simulates; ValueError (naming --env) unless it is the ant."""
    try:
        body, _ = parse_name(env)
    except ValueError as exc:
        raise ValueError(f"--env: {exc}") from None
    if body != "ant":
        raise ValueError(
            f"--env {env}: a {body} env; the locomotion expert is for the ant "
            "(antmaze-medium, antmaze-large, antmaze@MAP)"
        )
    return body


def is_expert_dir(out: Path) -> bool:
    try:
        return json.loads((out / rundir.CONFIG).read_text()).get("kind") == KIND
    except (OSError, ValueError, AttributeError):
        return False


def check_out_dir(out: Path, resume: bool) -> bool:
    """Is there a checkpoint to resume? ValueError for an --out that cannot be (re)used."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a directory")
    if not out.exists() or not any(out.iterdir()):
        return False
    if not is_expert_dir(out):
        raise ValueError(
            f"--out {out}: holds other files (not an expert training); choose a new or empty directory"
        )
    has_ckpt = (out / CHECKPOINT).exists()
    if not resume:
        if has_ckpt:
            raise ValueError(
                f"--out {out}: holds an expert training; pass --resume to continue it or choose another"
            )
        return False
    return has_ckpt


def warm_start_source(src: Path, env: str) -> dict[str, Any]:
    """What a warm start takes from expert directory `src`: its record, steps done and last α.

    ValueError (naming --init-from) for a directory that is not a finished expert of this body and
    feature layout."""
    if not is_expert_dir(src):
        raise ValueError(f"--init-from {src}: not an expert directory (no expert config.json)")
    record = rundir.read_json(src / rundir.CONFIG)
    if record.get("format") != FORMAT or record.get("features") != FEATURES_VERSION:
        raise ValueError(f"--init-from {src}: written by another version (format/features differ)")
    if parse_name(record["env"])[0] != parse_name(env)[0]:
        raise ValueError(f"--init-from {src}: an expert for {record['env']}, not for {env}")
    if not (src / rundir.WEIGHTS).exists():
        raise ValueError(f"--init-from {src}: no {rundir.WEIGHTS} (its training never stopped cleanly)")
    steps = int(_read_status(src).get("steps_done", 0))
    alpha = _last_logged(src / rundir.METRICS, "alpha")
    if steps <= 0 or alpha is None:
        raise ValueError(f"--init-from {src}: no finished steps or no logged temperature (alpha)")
    import hashlib

    sha = hashlib.sha256((src / rundir.WEIGHTS).read_bytes()).hexdigest()
    return {"record": record, "steps": steps, "alpha": alpha, "weights_sha256": sha}


def _last_logged(metrics_csv: Path, name: str) -> float | None:
    """The value of the last `name` row of a metrics.csv (None when there is none)."""
    import csv

    value = None
    try:
        with open(metrics_csv, newline="") as f:
            for row in csv.DictReader(f):
                if row["name"] == name and row["stage"] == STAGE:
                    value = float(row["value"])
    except OSError:
        return None
    return value


def _record(env: str, body: str, tc: TrainConfig, sc: SACConfig) -> dict[str, Any]:
    return {
        "kind": KIND,
        "format": FORMAT,
        "body": body,
        "env": env,
        "features": FEATURES_VERSION,
        "obs_dim": OBS_DIM,
        "feature_dim": FEATURE_DIM,
        "act_dim": ACT_DIM,
        "sac": sc.to_json(),
        "train": tc.to_json(),
    }


def _rng_state(rng: np.random.Generator) -> str:
    return json.dumps(rng.bit_generator.state)


def _set_rng_state(rng: np.random.Generator, text: str) -> None:
    rng.bit_generator.state = json.loads(text)


class _Run:
    """The loop's state: everything that goes into a checkpoint."""

    def __init__(self, tc: TrainConfig, sc: SACConfig, device: str) -> None:
        self.tc = tc
        self.agent = SAC(sc, FEATURE_DIM, ACT_DIM, device=device, seed=tc.seed)
        self.buffer = ReplayBuffer(sc.replay_capacity, FEATURE_DIM, ACT_DIM)
        self.arena = AntArena(tc.arena)
        self.env_rng = np.random.default_rng([tc.seed, 1])
        gear = float(self.arena.model.actuator_gear[0, 0])
        self.torque_std = action_noise_std(tc.arena.torque_noise, gear)  # in action units
        self.replay_rng = np.random.default_rng([tc.seed, 2])
        self.step = 0
        self.episodes = 0
        self.episode = np.zeros(3)  # return, length, Σ speed along the direction (this episode)
        self.window = np.zeros(6)  # since the last log: episodes, Σreturn, Σlength, falls, Σalong, steps
        self.arena.reset(self.env_rng)

    def warm_start(self, src: Path, source: dict[str, Any]) -> None:
        """Networks and temperature from `src` (see the module doc), the step count from its status."""
        agent = self.agent
        rundir.load_weights(src / rundir.WEIGHTS, {"actor": agent.actor, "critic": agent.critic})
        agent.target.load_state_dict(agent.critic.state_dict())
        with torch.no_grad():
            agent.log_alpha.fill_(float(np.log(source["alpha"])))
        self.step = source["steps"]

    def state_dict(self) -> dict[str, Any]:
        rb = self.buffer.state_dict()
        return {
            "format": FORMAT,
            "device_type": self.agent.device.type,
            "step": self.step,
            "episodes": self.episodes,
            "episode": torch.from_numpy(self.episode.copy()),
            "window": torch.from_numpy(self.window.copy()),
            "agent": self.agent.state_dict(),
            "replay": {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in rb.items()},
            "arena": torch.from_numpy(self.arena.get_state()),
            "env_rng": _rng_state(self.env_rng),
            "replay_rng": _rng_state(self.replay_rng),
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        if s.get("device_type", "cpu") != self.agent.device.type:
            raise ValueError(
                f"--device {self.agent.device.type}: the checkpoint was written on {s.get('device_type')} "
                "(random generators are per device); resume on that device"
            )
        self.step, self.episodes = int(s["step"]), int(s["episodes"])
        self.episode = s["episode"].numpy().copy()
        self.window = s["window"].numpy().copy()
        self.agent.load_state_dict(s["agent"])
        self.buffer.load_state_dict(
            {k: v.numpy() if torch.is_tensor(v) else v for k, v in s["replay"].items()}
        )
        self.arena.set_state(s["arena"].numpy())
        _set_rng_state(self.env_rng, s["env_rng"])
        _set_rng_state(self.replay_rng, s["replay_rng"])

    def env_step(self) -> None:
        """One action in the arena, its transition into the buffer, a reset if the episode ended."""
        arena, tc = self.arena, self.tc
        if arena.due_new_direction():
            arena.new_direction(self.env_rng)
        direction = arena.direction
        feat = features(arena.observation(), direction)
        if self.step < tc.start_steps:
            action = self.env_rng.uniform(-1.0, 1.0, size=ACT_DIM)
        else:
            action = self.agent.act(feat)
        applied = action
        if self.torque_std > 0:  # drawn only then, so runs without noise replay their stream
            applied = action + self.torque_std * self.env_rng.standard_normal(ACT_DIM)
        xy0 = arena.data.qpos[:2].copy()
        next_obs, r, terminal, time_limit = arena.step(applied)
        along = float(np.dot(next_obs[:2] - xy0, direction)) / arena.dt
        self.buffer.add(feat, action, r, features(next_obs, direction), terminal)
        self.step += 1
        self.episode += (r, 1.0, along)
        if terminal or time_limit:
            self.episodes += 1
            self.window[:5] += (1, self.episode[0], self.episode[1], float(terminal), self.episode[2])
            self.episode[:] = 0.0
            arena.reset(self.env_rng)
        self.window[5] += 1

    def log_values(self, info: dict[str, torch.Tensor] | None) -> dict[str, float]:
        w = self.window
        out = to_floats(info) if info else {}
        if w[0] > 0:
            out.update(
                episode_return=w[1] / w[0],
                episode_length=w[2] / w[0],
                fall_rate=w[3] / w[0],
                speed_along=w[4] / max(w[2], 1.0),
            )
        out["episodes"] = float(self.episodes)
        self.window[:] = 0.0
        return out


def train(
    out: str | Path,
    env: str,
    tc: TrainConfig | None = None,
    sc: SACConfig | None = None,
    device: str = "cpu",
    resume: bool = False,
    budget: Budget | None = None,
    progress: bool = True,
    tensorboard: bool = True,
    stop_after: int | None = None,
    init_from: str | Path | None = None,
    arena_changes: dict[str, Any] | None = None,
    sac_changes: dict[str, Any] | None = None,
) -> Path:
    """Train (or continue) the expert in `out`; returns `out`. `stop_after=k` stops after k env
    steps of this call without the stop-time checkpoint, as a killed process would (for tests).
    `init_from`: warm-start a new run from that expert directory (module doc). `arena_changes`:
    ArenaConfig fields set on top of `tc.arena` (a warm start: on top of the source's arena);
    `sac_changes` likewise for SACConfig (a warm start keeps the source's network shapes)."""
    out = Path(out)
    tc, sc, has_ckpt, source = _write_record(
        out, env, tc or TrainConfig(), sc or SACConfig(), resume, init_from, arena_changes or {},
        sac_changes or {},
    )
    run = _Run(tc, sc, device)
    if has_ckpt:
        run.load_state_dict(rundir.load_checkpoint(out / CHECKPOINT, device))
    elif source is not None:
        run.warm_start(Path(init_from), source)
    status = _read_status(out) if has_ckpt else {"calls": []}
    metrics = Metrics(
        out, run.step, (lambda r: int(r["global_step"]) <= run.step) if has_ckpt else None, tensorboard
    )
    call = _Call(clock0=budget.now() if budget else 0.0, wall0=time.perf_counter(), step0=run.step)
    stopped = _loop(out, run, call, metrics, budget, progress, stop_after)
    if stopped is None:
        return out  # as if killed: no stop-time checkpoint, no weights
    rundir.torch_save(out / CHECKPOINT, run.state_dict())
    rundir.save_weights(out / rundir.WEIGHTS, {"actor": run.agent.actor, "critic": run.agent.critic})
    wall = time.perf_counter() - call.wall0
    status["calls"].append(
        {
            "from_step": call.step0,
            "to_step": run.step,
            "stopped": stopped,
            "wall_s": round(wall, 2),
            "cpu_s": round(time.process_time(), 2),
            "steps_per_s": round((run.step - call.step0) / max(wall, 1e-9), 1),
            "device": device,
            "threads": torch.get_num_threads(),
        }
    )
    status.update(
        steps_done=run.step, steps_target=tc.steps, finished=run.step >= tc.steps, episodes=run.episodes
    )
    write_json(out / STATUS, status)
    return out


def _write_record(
    out: Path,
    env: str,
    tc: TrainConfig,
    sc: SACConfig,
    resume: bool,
    init_from: str | Path | None,
    arena_changes: dict[str, Any],
    sac_changes: dict[str, Any],
) -> tuple[TrainConfig, SACConfig, bool, dict[str, Any] | None]:
    """Check how the run starts (fresh, exact resume, warm start) and write its config.json.

    Returns the configs it trains with (a resume's recorded ones with today's `steps`; a warm start's
    SAC shapes and arena from the source), whether `out` holds a checkpoint, and the warm-start source."""
    body = check_env(env)
    has_ckpt = check_out_dir(out, resume)
    source = None
    if init_from is not None and has_ckpt:
        raise ValueError(f"--init-from: {out} already holds a checkpoint; --resume alone continues it")
    if init_from is not None:
        source = warm_start_source(Path(init_from), env)
        if tc.steps <= source["steps"]:
            raise ValueError(
                f"--steps {tc.steps}: {init_from} has done {source['steps']} steps already; ask for more"
            )
        sc = SACConfig(**source["record"]["sac"])  # the weights' shapes
        # The task the weights were trained on; arena rules the source predates take today's
        # defaults (healthy_up_min, speed_reward_cap, direction_every_min), and config.json
        # records the arena this run uses.
        tc.arena = ArenaConfig(**source["record"]["train"]["arena"])
    for flag, changes in (("--arena", arena_changes), ("--sac", sac_changes)):
        if has_ckpt and changes:
            raise ValueError(f"{flag}: a run's settings are fixed when it starts; --resume continues as is")
    tc.arena = arena_with(tc.arena, arena_changes)
    sc = sac_with(sc, sac_changes, warm=source is not None)
    if init_from is None and resume and not has_ckpt:
        print(f"{out}: no checkpoint to resume; starting from scratch", file=sys.stderr)
    if has_ckpt:
        record = rundir.read_json(out / rundir.CONFIG)
        _check_resume(record, env, tc, sc)
        steps = tc.steps
        tc = _train_config(record["train"])
        tc.steps = steps  # the run's target may be raised (or lowered) on resume
        sc = SACConfig(**record["sac"])
        init_record = record.get("init_from")
    else:
        init_record = (
            None
            if source is None
            else {
                "path": str(init_from),
                "steps": source["steps"],
                "alpha": source["alpha"],
                "weights_sha256": source["weights_sha256"],
            }
        )
    record = _record(env, body, tc, sc)
    if init_record is not None:
        record["init_from"] = init_record
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / rundir.CONFIG, record)
    return tc, sc, has_ckpt, source


def arena_with(arena: ArenaConfig, changes: dict[str, Any]) -> ArenaConfig:
    """`arena` with `changes` applied; ValueError naming --arena for an unknown field or bad value."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(ArenaConfig)}
    for key, value in changes.items():
        if key not in names:
            raise ValueError(f"--arena {key}: no such arena field (fields: {', '.join(sorted(names))})")
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not (isinstance(value, bool) if key == "random_yaw" else value is None or number):
            want = "true or false" if key == "random_yaw" else "a number"
            raise ValueError(f"--arena {key}={value!r}: expected {want}")
    new = dataclasses.replace(arena, **changes)
    if not (np.isfinite(new.torque_noise) and new.torque_noise >= 0):
        raise ValueError(f"--arena torque_noise={new.torque_noise}: must be a finite value >= 0")
    return new


SAC_SHAPES = ("hidden", "critic_layer_norm", "actor_layer_norm")  # what a warm start's weights fix


def sac_with(sc: SACConfig, changes: dict[str, Any], warm: bool) -> SACConfig:
    """`sc` with `changes` applied; ValueError naming --sac for an unknown field, a bad value, or
    (`warm`) a network shape the source's weights fix."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(SACConfig)}
    for key in changes:
        if key not in names:
            raise ValueError(f"--sac {key}: no such SAC field (fields: {', '.join(sorted(names))})")
        if warm and key in SAC_SHAPES:
            raise ValueError(f"--sac {key}: a warm start keeps the shapes of --init-from's networks")
    try:
        return SACConfig(**{**sc.to_json(), **changes})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--sac: {exc}") from None


@dataclass(frozen=True)
class _Call:
    """Where this call started: its budget clock, wall clock and step count."""

    clock0: float
    wall0: float
    step0: int


def _loop(
    out: Path,
    run: _Run,
    call: _Call,
    metrics: Metrics,
    budget: Budget | None,
    progress: bool,
    stop_after: int | None,
) -> str | None:
    """Env steps and SAC updates until the run's steps, the budget or a signal; logs, periodic
    checkpoints. Returns why it stopped ("steps", "budget", the signal), or None after `stop_after`
    steps (as if killed). Closes `metrics`."""
    tc, sc = run.tc, run.agent.cfg
    info: dict[str, torch.Tensor] | None = None
    stopped = "steps"
    from tdsg_learning.util import progress as progress_lib

    stop = StopRequest()
    bar = progress_lib.bar(total=tc.steps, initial=run.step, desc="expert sac", unit="step", enabled=progress,
                           dynamic_ncols=True, mininterval=1.0)  # fmt: skip
    try:
        stop.install()
        while run.step < tc.steps:
            if budget and budget.now() - call.clock0 >= budget.minutes * 60.0:
                stopped = "budget"
                break
            if stop.signal is not None:
                stopped = stop.signal
                break
            run.env_step()
            if run.buffer.size >= tc.update_after:  # = step in a run from scratch
                for _ in range(tc.updates_per_step):
                    info = run.agent.update(run.buffer.sample(sc.batch_size, run.replay_rng))
            bar.update(1)
            if run.step % tc.log_every == 0:
                values = run.log_values(info)
                values["steps_per_s"] = (run.step - call.step0) / max(time.perf_counter() - call.wall0, 1e-9)
                metrics.log(STAGE, run.step, run.step, values)
                bar.set_postfix(ret=f"{values.get('episode_return', float('nan')):.0f}",
                                v=f"{values.get('speed_along', float('nan')):.2f}")  # fmt: skip
            if run.step % tc.checkpoint_every == 0 and run.step < tc.steps:
                rundir.torch_save(out / CHECKPOINT, run.state_dict())
            if stop_after is not None and run.step - call.step0 >= stop_after:
                return None
    finally:
        stop.restore()
        bar.close()
        metrics.close()
    return stopped


def _train_config(d: dict) -> TrainConfig:
    """The TrainConfig a run recorded; arena fields it predates keep their old behaviour (off)."""
    d = dict(d)
    old = {"healthy_up_min": None, "speed_reward_cap": None, "direction_every_min": None}
    d["arena"] = ArenaConfig(**{**old, **d["arena"]})
    return TrainConfig(**d)


def _check_resume(record: dict, env: str, tc: TrainConfig, sc: SACConfig) -> None:
    if record.get("format") != FORMAT or record.get("features") != FEATURES_VERSION:
        raise ValueError(
            "--resume: the expert in --out was written by another version (format/features differ)"
        )
    if parse_name(record["env"])[0] != parse_name(env)[0]:
        raise ValueError(f"--env {env}: the expert in --out was trained for {record['env']}")
    if int(record["train"]["seed"]) != tc.seed:
        raise ValueError(
            f"--seed {tc.seed}: the training in --out was started with seed {record['train']['seed']}"
        )


def _read_status(out: Path) -> dict:
    try:
        return rundir.read_json(out / STATUS)
    except (OSError, ValueError):
        return {"calls": []}
