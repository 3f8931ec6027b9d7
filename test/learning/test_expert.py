"""The AntMaze locomotion expert (tdsg_learning.expert, `tdsg expert train|eval`): tiny configs only."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from cli_harness import error_line, run_cli
from safetensors.torch import load_file

from tdsg_learning.expert import features as F
from tdsg_learning.expert import sac as S
from tdsg_learning.expert.arena import AntArena, ArenaConfig, _quat_mul, is_healthy, reward, up_z
from tdsg_learning.expert.model import Expert
from tdsg_learning.expert.replay import ReplayBuffer
from tdsg_learning.expert.train import CHECKPOINT, Budget, TrainConfig, train

# Eager updates (fast=False): no compile time; test_fast_path_resume covers the compiled path.
TINY_SAC = S.SACConfig(
    hidden=(32, 32), batch_size=32, replay_capacity=300, fast=False
)  # 300 < steps: ring wraps


def tiny_train(steps: int = 400) -> TrainConfig:
    arena = ArenaConfig(episode_steps=150, direction_every=50)
    return TrainConfig(steps=steps, start_steps=100, update_after=100, log_every=50, checkpoint_every=100,
                       seed=3, arena=arena)  # fmt: skip


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# -- features and arena --------------------------------------------------------------------------
def test_features_do_not_depend_on_heading_or_position():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=29)
    obs[3:7] /= np.linalg.norm(obs[3:7])
    d = np.array([0.6, 0.8])
    yaw = 1.1
    qz = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    rz = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    turned = obs.copy()
    turned[:2] += (5.0, -3.0)  # elsewhere ...
    turned[3:7] = _quat_mul(qz, obs[3:7])  # ... turned by yaw, moving and commanded likewise
    turned[15:17] = rz @ obs[15:17]
    np.testing.assert_allclose(F.features(turned, rz @ d), F.features(obs, d), atol=1e-5)
    assert F.features(obs, d).shape == (29,) and F.features(obs[None], d[None]).shape == (1, 29)
    # Standing upright, facing +x: up is +z in the torso frame and the command is unchanged.
    upright = np.zeros(29)
    upright[3] = 1.0
    f = F.features(upright, d)
    np.testing.assert_allclose(f[1:4], [0, 0, 1])
    np.testing.assert_allclose(f[26:29], [0.6, 0.8, 0], atol=1e-7)


def test_arena_steps_like_the_antmaze_env():
    """Same state and actions: the arena's ant and antmaze-medium's ant move the same (away from walls)."""
    from tdsg_learning import envs

    env = envs.make("antmaze-medium", seed=0)
    obs = env.reset(start_cell=(4, 4))
    arena = AntArena()
    arena.reset(np.random.default_rng(0))
    arena.data.qpos[:] = obs[:15]
    arena.data.qvel[:] = obs[15:]
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(-1, 1, 8)
        obs = env.step(a).obs
        mine = arena.step(a)[0]
    env.close()
    np.testing.assert_allclose(mine, obs, atol=1e-6)


def test_arena_state_round_trip_is_exact():
    rng = np.random.default_rng(0)
    a, b = AntArena(), AntArena()
    a.reset(rng)
    for _ in range(30):
        a.step(rng.uniform(-1, 1, 8))
    b.set_state(a.get_state())
    acts = rng.uniform(-1, 1, (30, 8))
    out_a = [a.step(x)[0] for x in acts]
    out_b = [b.step(x)[0] for x in acts]
    assert np.array_equal(np.array(out_a), np.array(out_b)) and np.array_equal(a.direction, b.direction)


def test_an_ant_on_its_back_is_a_fall_unless_the_run_predates_the_rules():
    from tdsg_learning.expert.train import _train_config

    qpos = np.zeros(15)
    qpos[2], qpos[3] = 0.3, 1.0  # upright, low: in gymnasium's height range
    assert is_healthy(qpos, ArenaConfig())
    for degrees, upright in ((60, True), (120, False), (180, False)):  # rolled about the x axis
        h = math.radians(degrees) / 2
        qpos[3:7] = [math.cos(h), math.sin(h), 0.0, 0.0]
        assert math.isclose(up_z(qpos[3:7]), math.cos(math.radians(degrees)), abs_tol=1e-12)
        assert is_healthy(qpos, ArenaConfig()) is upright
        assert is_healthy(qpos, ArenaConfig(healthy_up_min=None))  # the height rule alone
    # In the arena: an ant set down on its back ends the episode as a fall (a true terminal).
    for cfg, fell in ((ArenaConfig(), True), (ArenaConfig(healthy_up_min=None), False)):
        arena = AntArena(cfg)
        arena.reset(np.random.default_rng(0))
        arena.data.qpos[2], arena.data.qpos[3:7] = 0.4, [0.0, 1.0, 0.0, 0.0]
        arena.data.qvel[:] = 0.0
        assert arena.step(np.zeros(8))[2] is fell
    # A run recorded before these rules existed resumes without them (its training is reproduced).
    d = TrainConfig().to_json()
    del d["arena"]["healthy_up_min"], d["arena"]["speed_reward_cap"], d["arena"]["direction_every_min"]
    assert _train_config(d).arena.healthy_up_min is None
    assert _train_config(d).arena.speed_reward_cap is None
    assert _train_config(d).arena.direction_every_min is None
    now = _train_config(TrainConfig().to_json()).arena
    assert now.healthy_up_min == 0.0 and now.speed_reward_cap == 1.5 and now.direction_every_min == 20


def _turn_steps(arena: AntArena, rng: np.random.Generator, steps: int) -> list[int]:
    """The steps at which the training loop's rule (check, then step) gives a new direction."""
    turns = []
    for _ in range(steps):
        if arena.due_new_direction():
            arena.new_direction(rng)
            turns.append(arena.t)
        arena.step(np.zeros(8))
    return turns


def test_direction_intervals_vary_and_old_runs_keep_theirs():

    cfg = ArenaConfig(episode_steps=10_000, healthy_z_min=-1e9, healthy_z_max=1e9, healthy_up_min=None)
    # Varying: every interval in [min, max], not all equal.
    arena = AntArena(cfg)
    arena.reset(np.random.default_rng(1))
    turns = _turn_steps(arena, np.random.default_rng(2), 2000)
    gaps = np.diff([0, *turns])
    assert gaps.min() >= 20 and gaps.max() <= 100 and len(set(gaps.tolist())) > 5
    # A run from before the field: exactly every 100 steps, and the rng draws only the angle
    # (so its random stream, and so its training, is what it was).
    old = AntArena(replace(cfg, direction_every_min=None))
    old.reset(np.random.default_rng(1))
    rng = np.random.default_rng(2)
    assert _turn_steps(old, rng, 450) == [100, 200, 300, 400]
    ref = np.random.default_rng(2)
    ref.uniform(size=4)
    assert rng.uniform() == ref.uniform()
    # Exact resume of both layouts, including a checkpoint taken at a turn step (before its check).
    for c in (cfg, replace(cfg, direction_every_min=None)):
        a = AntArena(c)
        a.reset(np.random.default_rng(3))
        r = np.random.default_rng(4)
        _turn_steps(a, r, 100)
        b = AntArena(c)
        b.set_state(a.get_state())
        state = r.bit_generator.state
        r2 = np.random.default_rng()
        r2.bit_generator.state = state
        assert _turn_steps(a, r, 300) == _turn_steps(b, r2, 300)
    with pytest.raises(ValueError, match="arena state has"):
        AntArena(cfg).set_state(AntArena(replace(cfg, direction_every_min=None)).get_state())


def test_reward_caps_the_speed_it_pays_for():
    a = np.full(8, 0.5)  # control cost 0.5 * 8 * 0.25 = 1.0
    d = np.array([0.0, 1.0])
    for vy, capped in ((3.0, 1.5), (1.0, 1.0), (-2.0, -2.0)):
        v = np.array([0.0, vy])
        assert math.isclose(reward(v, d, a, True, ArenaConfig()), capped + 1.0 - 1.0)
        uncapped = ArenaConfig(speed_reward_cap=None)
        assert math.isclose(reward(v, d, a, False, uncapped), vy - 1.0)


def test_bfs_waypoint_is_the_next_cell_centre_then_the_goal():
    from tdsg_learning.envs.maze import geometry
    from tdsg_learning.expert.oracle import bfs_waypoint

    maze = geometry("medium", scale=4.0)
    goal = np.array(maze.cell_to_xy(6, 6)) + 0.3
    path = maze.shortest_path((1, 1), (6, 6))
    xy = np.array(maze.cell_to_xy(1, 1)) + 0.5
    np.testing.assert_allclose(bfs_waypoint(maze, xy, goal), maze.cell_to_xy(*path[1]))
    np.testing.assert_allclose(bfs_waypoint(maze, np.array(maze.cell_to_xy(6, 6)), goal), goal)


# -- replay buffer --------------------------------------------------------------------------------
def test_replay_round_trip_and_ring():
    rng = np.random.default_rng(0)
    rb = ReplayBuffer(5, 3, 2)
    rows = [
        (rng.normal(size=3), rng.normal(size=2), float(i), rng.normal(size=3), i % 3 == 0) for i in range(7)
    ]
    for r in rows:
        rb.add(*r)
    assert rb.size == 5 and rb.pos == 2
    np.testing.assert_array_equal(rb.reward, [5, 6, 2, 3, 4])  # rows 0 and 1 overwritten by 5 and 6
    np.testing.assert_array_equal(rb.terminal, [0, 1, 0, 1, 0])
    other = ReplayBuffer(5, 3, 2)
    other.load_state_dict(rb.state_dict())
    for k in ReplayBuffer.FIELDS:
        np.testing.assert_array_equal(getattr(other, k), getattr(rb, k))
    assert (other.size, other.pos) == (rb.size, rb.pos)
    s1, s2 = rb.sample(8, np.random.default_rng(4)), other.sample(8, np.random.default_rng(4))
    assert all(np.array_equal(s1[k], s2[k]) for k in ReplayBuffer.FIELDS)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(6, 3, 2).load_state_dict(rb.state_dict())


# -- SAC losses against a hand computation --------------------------------------------------------
def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy()


def _hand_sample(mean: np.ndarray, log_std: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """tanh Gaussian sample and log density, written out in float64."""
    u = mean + np.exp(log_std) * noise
    log_n = -0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.tanh(u), (log_n - np.log(1.0 - np.tanh(u) ** 2)).sum(-1)


def test_sac_losses_match_a_hand_computation():
    cfg = S.SACConfig(hidden=(4,), batch_size=5)
    agent = S.SAC(cfg, 3, 2, seed=0)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():  # targets differ from the critics, as they do after a few updates
        for p in agent.target.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    batch = {
        "obs": torch.randn(5, 3, generator=g),
        "action": torch.rand(5, 2, generator=g) * 2 - 1,
        "reward": torch.randn(5, generator=g),
        "next_obs": torch.randn(5, 3, generator=g),
        "terminal": torch.tensor([0.0, 1.0, 0.0, 0.0, 1.0]),
    }
    noise_next, noise = torch.randn(5, 2, generator=g), torch.randn(5, 2, generator=g)
    alpha, gamma = torch.tensor(0.3), 0.9

    def q(net: S.Critic, o: np.ndarray, a: np.ndarray) -> np.ndarray:  # the shared MLP, tested elsewhere
        return _np(net(torch.tensor(o, dtype=torch.float32), torch.tensor(a, dtype=torch.float32)))

    b = {k: _np(v) for k, v in batch.items()}
    m, ls = (_np(t) for t in agent.actor(batch["next_obs"]))
    a2, lp2 = _hand_sample(m, ls, _np(noise_next))
    y = b["reward"] + gamma * (1 - b["terminal"]) * (q(agent.target, b["next_obs"], a2).min(0) - 0.3 * lp2)
    q_now = q(agent.critic, b["obs"], b["action"])
    want_critic = ((q_now[0] - y) ** 2).mean() + ((q_now[1] - y) ** 2).mean()
    loss, info = S.critic_loss(agent.actor, agent.critic, agent.target, batch, noise_next, alpha, gamma)
    assert float(loss.detach()) == pytest.approx(want_critic, rel=1e-5)
    assert float(info["target_mean"]) == pytest.approx(y.mean(), rel=1e-5, abs=1e-6)

    m, ls = (_np(t) for t in agent.actor(batch["obs"]))
    a1, lp1 = _hand_sample(m, ls, _np(noise))
    want_actor = (0.3 * lp1 - q(agent.critic, b["obs"], a1).min(0)).mean()
    loss, info = S.actor_loss(agent.actor, agent.critic, batch, noise, alpha)
    assert float(loss.detach()) == pytest.approx(want_actor, rel=1e-5)
    np.testing.assert_allclose(_np(info["log_prob"]), lp1, rtol=1e-5, atol=1e-5)

    log_alpha = torch.tensor(math.log(0.3), requires_grad=True)
    loss, _ = S.alpha_loss(log_alpha, info["log_prob"], -2.0)
    assert float(loss.detach()) == pytest.approx(-(math.log(0.3) * (lp1 - 2.0)).mean(), rel=1e-5)
    loss.backward()  # d/dlogα = −E[log π + H̄]: α grows when the entropy is below the target
    assert float(log_alpha.grad) == pytest.approx(-(lp1 - 2.0).mean(), rel=1e-5)


@pytest.mark.parametrize("fast", [False, True])
def test_update_steps_every_network(fast):
    agent = S.SAC(S.SACConfig(hidden=(8,), batch_size=4, fast=fast), 3, 2, seed=0)
    rng = np.random.default_rng(0)
    batch = {
        "obs": rng.normal(size=(4, 3)).astype(np.float32),
        "action": rng.uniform(-1, 1, (4, 2)).astype(np.float32),
        "reward": rng.normal(size=4).astype(np.float32),
        "next_obs": rng.normal(size=(4, 3)).astype(np.float32),
        "terminal": np.zeros(4, np.float32),
    }
    before = {k: v.clone() for k, v in agent.target.state_dict().items()}
    info = agent.update(batch)
    assert set(info) >= {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"}
    assert all(p.requires_grad for p in agent.critic.parameters())
    assert float(agent.log_alpha.detach()) != 0.0  # the temperature moved (init_alpha 1)
    after = agent.target.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # Polyak step happened


# -- training: checkpoints, kill, resume ---------------------------------------------------------
def _weights(path) -> dict[str, torch.Tensor]:
    return load_file(str(path / "weights.safetensors"))


def test_killed_and_budget_stopped_runs_resume_to_the_uninterrupted_weights(tmp_path):
    straight = train(
        tmp_path / "a", "antmaze-medium", tiny_train(), TINY_SAC, progress=False, tensorboard=False
    )
    b = tmp_path / "b"
    train(b, "antmaze-medium", tiny_train(), TINY_SAC, progress=False, tensorboard=False, stop_after=230)
    assert not (b / "weights.safetensors").exists()  # "killed": only the periodic checkpoint at 200
    assert int(torch.load(b / CHECKPOINT, weights_only=True)["step"]) == 200
    # A call whose time budget (20 ms: a few steps anywhere) runs out part-way writes a checkpoint
    # where it stopped ...
    train(b, "antmaze-medium", tiny_train(), TINY_SAC, resume=True, progress=False, tensorboard=False,
          budget=Budget(0.02 / 60, "wall"))  # fmt: skip
    import json

    status = json.loads((b / "status.json").read_text())
    assert status["calls"][-1]["stopped"] == "budget" and 200 < status["steps_done"] < 400
    # ... and the next one finishes the run: the same weights, bit for bit, as the straight run.
    train(b, "antmaze-medium", tiny_train(), TINY_SAC, resume=True, progress=False, tensorboard=False)
    wa, wb = _weights(straight), _weights(b)
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    steps = [int(r.split(",")[2]) for r in (b / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps[-1] == 400  # rows after the checkpoint were truncated
    # The loaded expert acts as the trained actor does (deterministic: tanh of the mean).
    ex = Expert(b)
    obs, d = np.zeros((2, 29)), np.array([[1.0, 0.0], [0.0, 2.0]])
    obs[:, 2], obs[:, 3] = 0.75, 1.0
    a = ex.act(obs, d)
    assert a.shape == (2, 8) and np.all(np.abs(a) <= 1)
    # One observation goes through the numpy copy of the actor (nn/inference): same up to rounding.
    np.testing.assert_allclose(ex.act(obs[0], d[0]), a[0], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="ant"):
        ex.check_body("pointmaze-medium")


def test_sigint_stops_cleanly_with_a_checkpoint_at_the_last_step(tmp_path):
    import json
    import os
    import signal
    import threading
    import time

    metrics = tmp_path / "a" / "metrics.csv"
    done = threading.Event()

    def interrupt() -> None:  # once the loop logged a row (its handler is installed by then)
        while not done.is_set():
            if metrics.exists() and len(metrics.read_text().splitlines()) > 1:
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.02)

    before = signal.getsignal(signal.SIGINT)  # SIG_IGN when the suite runs as a background job
    threading.Thread(target=interrupt, daemon=True).start()
    try:
        train(
            tmp_path / "a", "antmaze-medium", tiny_train(10**6), TINY_SAC, progress=False, tensorboard=False
        )
    finally:
        done.set()
    status = json.loads((tmp_path / "a" / "status.json").read_text())
    assert status["calls"][-1]["stopped"] == "SIGINT" and 0 < status["steps_done"] < 10**6
    assert int(torch.load(tmp_path / "a" / CHECKPOINT, weights_only=True)["step"]) == status["steps_done"]
    assert (tmp_path / "a" / "weights.safetensors").exists()
    assert signal.getsignal(signal.SIGINT) == before  # the caller's handler is back


def test_warm_start_takes_weights_temperature_and_steps_then_trains_on(tmp_path):
    import csv
    import json

    kw = {"progress": False, "tensorboard": False}
    a = train(tmp_path / "a", "antmaze-medium", tiny_train(200), TINY_SAC, **kw)
    with open(a / "metrics.csv", newline="") as f:
        alpha_a = [float(r["value"]) for r in csv.DictReader(f) if r["name"] == "alpha"][-1]
    # 250 steps: the new buffer holds 50 transitions < update_after (100), so nothing is updated
    # yet and every network is still exactly the source's.
    b = train(tmp_path / "b", "antmaze-medium", tiny_train(250), TINY_SAC, init_from=a, **kw)
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    ckpt = torch.load(b / CHECKPOINT, weights_only=True)
    assert int(ckpt["step"]) == 250 and int(ckpt["replay"]["size"]) == 50
    assert math.isclose(float(ckpt["agent"]["log_alpha"].exp()), alpha_a, rel_tol=1e-5)
    assert torch.equal(ckpt["agent"]["target"]["net.weights.0"], wa["critic.net.weights.0"])
    status = json.loads((b / "status.json").read_text())
    assert status["calls"][-1]["from_step"] == 200 and status["steps_done"] == 250
    record = json.loads((b / "config.json").read_text())["init_from"]
    assert record["steps"] == 200 and record["path"] == str(a)
    # A warm-started run resumes like any other, and trains once its buffer has refilled.
    train(b, "antmaze-medium", tiny_train(400), TINY_SAC, resume=True, **kw)
    wb = _weights(b)
    assert any(not torch.equal(wa[k], wb[k]) for k in wa)
    assert json.loads((b / "config.json").read_text())["init_from"] == record  # kept on resume
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        train(b, "antmaze-medium", tiny_train(600), TINY_SAC, resume=True, init_from=a, **kw)
    with pytest.raises(ValueError, match=r"--steps 200: .* 200 steps already"):
        train(tmp_path / "c", "antmaze-medium", tiny_train(200), TINY_SAC, init_from=a, **kw)
    with pytest.raises(ValueError, match="--init-from .*not an expert"):
        train(tmp_path / "c", "antmaze-medium", tiny_train(300), TINY_SAC, init_from=tmp_path, **kw)


def test_torque_noise_perturbs_the_world_not_the_stored_actions(tmp_path):
    """`torque_noise` adds N(0, σ²) to the applied torques only (σ in the collector's unit), and a
    noisy run still resumes bit-identically; `arena_changes` sets it on a warm start."""
    from tdsg_learning.expert import train as T

    def run(noise: float, steps: int) -> tuple[T._Run, np.ndarray]:
        tc = tiny_train(steps)
        tc.arena = replace(tc.arena, torque_noise=noise)
        r = T._Run(tc, TINY_SAC, "cpu")
        applied, step = [], r.arena.step
        r.arena.step = lambda a: (applied.append(np.array(a)), step(a))[1]
        for _ in range(steps):
            r.env_step()
        return r, np.array(applied)

    n = 280  # < the buffer's 300 rows: row i is step i
    (quiet, quiet_applied), (noisy, noisy_applied) = run(0.0, n), run(0.5, n)
    assert noisy.torque_std == pytest.approx(0.5 * 30 / 150) and quiet.torque_std == 0.0
    # The buffer keeps the chosen action; the arena got it plus N(0, 0.1²) per motor.
    assert np.array_equal(quiet.buffer.action[:n], quiet_applied.astype(np.float32))  # stored as float32
    diff = noisy_applied - noisy.buffer.action[:n]
    assert abs(diff.std() - 0.1) < 0.01 and abs(diff.mean()) < 0.01
    assert not np.array_equal(quiet.buffer.next_obs[0], noisy.buffer.next_obs[0])
    kw = {"progress": False, "tensorboard": False}
    a = train(tmp_path / "a", "antmaze-medium", tiny_train(200), TINY_SAC, **kw)
    b = train(tmp_path / "b", "antmaze-medium", tiny_train(400), TINY_SAC, init_from=a,
              arena_changes={"torque_noise": 0.5, "healthy_reward": 2.0}, **kw)  # fmt: skip
    c = train(tmp_path / "c", "antmaze-medium", tiny_train(400), TINY_SAC, init_from=a,
              arena_changes={"torque_noise": 0.5, "healthy_reward": 2.0}, stop_after=120, **kw)  # fmt: skip
    train(c, "antmaze-medium", tiny_train(400), TINY_SAC, resume=True, **kw)
    wb, wc = _weights(b), _weights(c)
    assert all(torch.equal(wb[k], wc[k]) for k in wb)
    import json

    arena = json.loads((b / "config.json").read_text())["train"]["arena"]
    assert arena["torque_noise"] == 0.5 and arena["healthy_reward"] == 2.0 and arena["episode_steps"] == 150
    with pytest.raises(ValueError, match="--arena: a run's settings are fixed"):
        train(c, "antmaze-medium", tiny_train(500), TINY_SAC, resume=True,
              arena_changes={"torque_noise": 0.1}, **kw)  # fmt: skip
    # SAC settings on a warm start: rates and sizes may change, the weights' shapes may not.
    e = train(tmp_path / "e", "antmaze-medium", tiny_train(250), TINY_SAC, init_from=a,
              sac_changes={"actor_lr": 1e-4}, **kw)  # fmt: skip
    assert json.loads((e / "config.json").read_text())["sac"]["actor_lr"] == 1e-4
    ckpt = torch.load(e / CHECKPOINT, weights_only=True)
    assert ckpt["agent"]["opt_actor"]["param_groups"][0]["lr"] == 1e-4
    assert ckpt["agent"]["opt_critic"]["param_groups"][0]["lr"] == TINY_SAC.critic_lr
    with pytest.raises(ValueError, match="--sac hidden: a warm start keeps the shapes"):
        train(tmp_path / "f", "antmaze-medium", tiny_train(250), TINY_SAC, init_from=a,
              sac_changes={"hidden": [16, 16]}, **kw)  # fmt: skip
    with pytest.raises(ValueError, match="--sac: a run's settings are fixed"):
        train(e, "antmaze-medium", tiny_train(300), TINY_SAC, resume=True, sac_changes={"tau": 0.01}, **kw)
    for changes, pattern in (({"speed": 1.0}, "--arena speed: no such arena field"),
                             ({"torque_noise": -1.0}, "torque_noise=-1.0: must be"),
                             ({"ctrl_cost": "x"}, "ctrl_cost='x': expected a number")):  # fmt: skip
        with pytest.raises(ValueError, match=pattern):
            train(tmp_path / "d", "antmaze-medium", tiny_train(400), TINY_SAC, arena_changes=changes, **kw)


@pytest.mark.slow
def test_fast_path_resume_is_bit_identical_too(tmp_path):
    """The compiled update (the default) resumes exactly as well (~1-2 min: two compilations)."""
    sac = S.SACConfig(hidden=(32, 32), batch_size=32, replay_capacity=300, fast=True)
    kw = {"progress": False, "tensorboard": False}
    train(tmp_path / "a", "antmaze-medium", tiny_train(250), sac, **kw)
    train(tmp_path / "b", "antmaze-medium", tiny_train(250), sac, stop_after=150, **kw)
    train(tmp_path / "b", "antmaze-medium", tiny_train(250), sac, resume=True, **kw)
    wa, wb = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_falls_are_counted_by_rule_as_the_collector_drives():
    """`evaluate.falls`: an ant given no torque never falls; one kicked with full random torques
    falls, each fall under exactly one rule, recoveries no more than falls; the rules by hand."""
    from tdsg_learning.expert import evaluate as E

    class Torques:  # the part of Expert the collector's oracle uses
        def __init__(self, scale: float) -> None:
            self.scale, self.rng = scale, np.random.default_rng(0)

        def check_body(self, env: str) -> None:
            pass

        def act_toward(self, obs: np.ndarray, xy: np.ndarray) -> np.ndarray:
            return self.scale * np.sign(self.rng.uniform(-1, 1, 8))

    still = E.falls(Torques(0.0), "antmaze-medium", 400, noise=0.0)
    assert still["falls"] == 0 and still["falls_per_1000_steps"] == 0.0
    wild = E.falls(Torques(1.0), "antmaze-medium", 1500, noise=0.2, seed=1)
    assert wild["falls"] > 0 and wild["falls"] == sum(wild["by_rule"].values())
    assert all(wild["recovered"][k] <= wild["by_rule"][k] for k in E.FALL_KINDS)
    assert wild["falls_per_1000_steps"] == pytest.approx(1000 * wild["falls"] / 1500)
    rule, up = ArenaConfig(), np.array([1.0, 0.0, 0.0, 0.0])
    assert E.fall_kind(np.r_[0, 0, 0.1, up], rule) == "low"
    assert wild["hops_then_fell"] <= wild["hops"]
    assert E.fall_kind(np.r_[0, 0, 0.5, 0.0, 1.0, 0.0, 0.0], rule) == "roll"  # on its back


# -- the CLI --------------------------------------------------------------------------------------
def test_cli_train_and_eval_end_to_end(tmp_path):
    out = tmp_path / "ant"
    p = run_cli(
        "expert", "train", "--env", "antmaze-medium", "--out", str(out), "--steps", "300", "--no-progress"
    )
    assert p.returncode == 0, p.stderr
    assert f"expert: {out}" in p.stdout.strip().splitlines()[-1]
    for name in ("config.json", "weights.safetensors", "status.json", "metrics.csv", "checkpoints/latest.pt"):
        assert (out / name).exists(), name
    assert any((out / "tb").iterdir())
    p = run_cli("expert", "train", "--env", "antmaze-medium", "--out", str(out), "--steps", "400", "--resume",
                "--update-after", "10", "--no-progress")  # fmt: skip
    error_line(p, 2, r"--update-after: a run's settings are fixed")
    p = run_cli("expert", "train", "--env", "antmaze-medium", "--out", str(out), "--steps", "400", "--resume",
                "--no-progress")  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "400 / 400 steps, finished" in p.stdout
    p = run_cli("expert", "eval", "--expert", str(out), "--env", "antmaze-medium", "--episodes", "2",
                "--speed-episodes", "1", "--suite-episodes", "1", "--fall-steps", "200")  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "m/s" in p.stdout and "one-cell waypoints in antmaze-medium" in p.stdout
    import json

    report = json.loads((out / "eval.json").read_text())
    assert report["waypoints"]["episodes"] == 2 and "speed_along" in report["speed"]
    assert report["suite"]["episodes"] == 5 and set(report["suite"]["per_task"]) == {"1", "2", "3", "4", "5"}
    assert "suite of antmaze-medium" in p.stdout
    assert "falls in 200 steps of collection driving at noise 0.2" in p.stdout
    assert report["falls"]["steps"] == 200 and report["falls"]["noise"] == 0.2


def test_cli_bad_input_is_one_line_exit_2(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    cases = [
        (
            ["train", "--env", "pointmaze-medium", "--out", str(tmp_path / "x")],
            r"--env pointmaze-medium: a point env",
        ),
        (["train", "--env", "antmaze-huge", "--out", str(tmp_path / "x")], r"--env: unknown environment"),
        (["train", "--env", "antmaze-medium", "--out", str(other)], r"--out .*holds other files"),
        (["train", "--env", "antmaze-medium", "--out", str(tmp_path / "x"), "--steps", "0"], r"--steps 0"),
        (["train", "--env", "antmaze-medium", "--out", str(tmp_path / "x"), "--minutes", "0"], r"--minutes"),
        (
            ["train", "--env", "antmaze-medium", "--out", str(tmp_path / "x"), "--init-from", str(other)],
            r"--init-from .*not an expert directory",
        ),
        (
            ["train", "--env", "antmaze-medium", "--out", str(tmp_path / "x"), "--arena", "gear=30"],
            r"--arena gear: no such arena field",
        ),
        (["eval", "--expert", str(tmp_path / "none"), "--env", "antmaze-medium"], r"--expert .*none"),
        (["eval", "--expert", "experts/ant", "--env", "antmaze-medium", "--noise", "-1"], r"--noise -1.0"),
        (
            ["eval", "--expert", "experts/ant", "--env", "antmaze-medium", "--fall-steps", "-5"],
            r"--fall-steps -5",
        ),
        (["eval", "--expert", str(other), "--env", "pointmaze-large"], r"--env pointmaze-large"),
    ]
    for args, pattern in cases:
        error_line(run_cli("expert", *args, timeout=120), 2, pattern)
