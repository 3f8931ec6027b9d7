"""Goal samplers and TD-aware subgoal sampling (Alg. 1) against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdsg_learning.data import sampling
from tdsg_learning.data.sampling import GCDataset, GoalMix, TDSubgoalSampler, trajectory_ends

torch.set_num_threads(1)


def _dataset(lengths, seed=0, obs_dim=3):
    n = sum(lengths)
    term = np.zeros(n, dtype=np.float32)
    term[np.cumsum(lengths) - 1] = 1
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    act = rng.normal(size=(n, 2)).astype(np.float32)
    return GCDataset(obs, act, term, seed=seed), term


def test_trajectory_ends_and_valid_transitions():
    ends = trajectory_ends(np.array([0, 0, 1, 0, 1, 0, 0]))
    assert ends.tolist() == [2, 2, 2, 4, 4, 6, 6]  # the unterminated tail ends at the last index
    data, _ = _dataset([3, 2, 4])
    assert data.valid.tolist() == [0, 1, 3, 5, 6, 7]
    idx = data.sample_indices(5000)
    assert set(idx.tolist()) == set(data.valid.tolist())
    assert torch.all(data.ends[idx + 1] == data.ends[idx])  # t + 1 stays in the trajectory


def test_bad_dataset_errors_are_clear():
    with pytest.raises(ValueError, match="disagree"):
        GCDataset(np.zeros((5, 2)), np.zeros((4, 1)), np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        GCDataset(np.full((3, 2), np.nan), np.zeros((3, 1)), np.array([0, 0, 1]))
    with pytest.raises(ValueError, match="sum to 1"):
        GoalMix(0.5, 0.5, 0.5)


def test_goal_mix_proportions():
    # Long trajectories, so a random goal almost never equals the state or lands later in its trajectory.
    data, _ = _dataset([2000] * 50, seed=1)
    n = 200_000
    idx = data.sample_indices(n)
    mix = GoalMix(0.2, 0.5, 0.3, geometric=True)
    goal = data.sample_goals(idx, mix, discount=0.99)
    same_state = (goal == idx).float().mean().item()
    later_same_traj = ((goal > idx) & (data.ends[goal] == data.ends[idx])).float().mean().item()
    # Random goals land in the same trajectory after idx with probability ≈ (#later)/N; account for it.
    later_by_chance = ((data.ends[idx] - idx).float() / data.size).mean().item() * 0.3
    assert same_state == pytest.approx(0.2, abs=0.005)
    assert later_same_traj == pytest.approx(0.5 + later_by_chance, abs=0.006)
    # ψ's mix: no current goals; 0.625 future.
    goal2 = data.sample_goals(idx, GoalMix(0.0, 0.625, 0.375), discount=0.99)
    frac = ((goal2 > idx) & (data.ends[goal2] == data.ends[idx])).float().mean().item()
    assert frac == pytest.approx(0.625 + later_by_chance * 0.375 / 0.3, abs=0.006)


def test_geometric_future_offsets():
    data, _ = _dataset([100_000], seed=2)
    idx = torch.zeros(100_000, dtype=torch.int64)
    off = (data.future_indices(idx, geometric=True, discount=0.99) - idx).double()
    # Geom(p = 0.01) on {1, 2, ...}: mean 1/p = 100, P(offset = 1) = p.
    assert off.min().item() >= 1
    assert off.mean().item() == pytest.approx(100.0, rel=0.02)
    assert (off == 1).double().mean().item() == pytest.approx(0.01, abs=0.002)
    # Capped at the trajectory end; the uniform variant stays inside (idx, end].
    short, _ = _dataset([5, 5])
    i = torch.tensor([0, 3, 4, 5] * 1000)
    g = short.future_indices(i, geometric=True, discount=0.5)
    assert torch.all(g <= short.ends[i]) and torch.all((g > i) | (i == short.ends[i]))
    u = short.future_indices(i, geometric=False, discount=0.99)
    assert torch.all(u <= short.ends[i]) and torch.all((u > i) | (i == short.ends[i]))
    assert set(u[i == 0].tolist()) == {1, 2, 3, 4}


def test_fixed_step_subgoals_and_uniform_directions():
    data, _ = _dataset([10, 10])
    assert data.fixed_step_subgoals(torch.tensor([0, 5, 12]), 4).tolist() == [4, 9, 16]
    d = data.uniform_directions(50_000, 3)
    assert torch.allclose(d.norm(dim=-1), torch.ones(50_000), atol=1e-5)
    assert d.mean(0).abs().max().item() < 0.02  # centred on the sphere


def _brute_force_candidates(h, ends, d_min, d_max, max_offset=None, offsets=None):
    """Alg. 1 written as the plain loop it describes."""
    n = h.shape[0]
    out = []
    for i in range(n):
        cands = []
        for j in range(i + 1, ends[i] + 1):
            o = j - i
            if offsets is not None and o not in offsets:
                continue
            if max_offset is not None and o > max_offset:
                continue
            d = float(np.linalg.norm(h[j] - h[i]))
            if d_min < d < d_max:
                cands.append(j)
        out.append(cands)
    return out


@pytest.mark.parametrize("blocks", [(17, None), (7, 20)], ids=["one-super-block", "many-super-blocks"])
@pytest.mark.parametrize("variant", ["any", "max_offset", "discrete"])
def test_td_subgoal_sampler_equals_brute_force(variant, blocks, monkeypatch):
    chunk, super_rows = blocks
    if super_rows is not None:
        # Blocks of 7 states inside super-blocks of 20: pairs are gathered across many boundaries.
        monkeypatch.setattr(sampling, "SUPER_ROWS", super_rows)
    lengths = [40, 1, 25, 60]
    data, term = _dataset(lengths, seed=3)
    # A random walk in TD space, so distance grows (noisily) with the offset.
    rng = np.random.default_rng(4)
    h = np.cumsum(rng.normal(scale=1.0, size=(data.size, 4)), axis=0).astype(np.float32)
    ends = trajectory_ends(term)
    kw = {"any": {}, "max_offset": {"max_offset": 7}, "discrete": {"offsets": (2, 4, 8, 16)}}[variant]
    sampler = TDSubgoalSampler(data, torch.tensor(h), 2.0, 4.0, chunk=chunk, **kw)
    ref = _brute_force_candidates(h, ends, 2.0, 4.0, kw.get("max_offset"), kw.get("offsets"))
    for i in range(data.size):
        c = int(sampler.counts[i])
        got = sorted(i + int(o) for o in sampler.offsets[int(sampler.ptr[i]) : int(sampler.ptr[i]) + c])
        assert got == ref[i], f"state {i}"
    # Sampling: in-window draws come from the candidate set, roughly uniformly.
    rich = max(range(data.size), key=lambda i: len(ref[i]))
    idx = torch.full((20_000,), rich, dtype=torch.int64)
    sub, inside = sampler.sample(idx)
    assert torch.all(inside)
    vals, counts = np.unique(sub.numpy(), return_counts=True)
    assert vals.tolist() == ref[rich]
    assert counts.min() / counts.max() > 0.8
    # Fallback: states without candidates get the later state nearest the window (or themselves at the end).
    for i in range(data.size):
        if ref[i]:
            continue
        s, ins = sampler.sample(torch.tensor([i]))
        assert not bool(ins[0])
        if i == ends[i]:
            assert int(s[0]) == i
            continue
        allowed = [
            i + o
            for o in range(1, ends[i] - i + 1)
            if (kw.get("offsets") is None or o in kw["offsets"])
            and (kw.get("max_offset") is None or o <= kw["max_offset"])
        ]
        if not allowed:
            assert int(s[0]) == i
            continue
        gaps = [max(abs(float(np.linalg.norm(h[j] - h[i])) - 3.0) - 1.0, 0.0) for j in allowed]
        assert gaps[allowed.index(int(s[0]))] == pytest.approx(min(gaps), abs=1e-5)
    valid = data.valid.numpy()
    assert sampler.stats.states_with_candidate == pytest.approx(np.mean([len(ref[i]) > 0 for i in valid]))


def test_sampler_is_reproducible_from_generator_state():
    data, _ = _dataset([300, 300], seed=5)
    state = data.rng_state()
    a = data.sample_goals(data.sample_indices(64), GoalMix(0.2, 0.5, 0.3), 0.99)
    data.set_rng_state(state)
    b = data.sample_goals(data.sample_indices(64), GoalMix(0.2, 0.5, 0.3), 0.99)
    assert torch.equal(a, b)
