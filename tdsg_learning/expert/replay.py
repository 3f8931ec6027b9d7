"""The replay buffer: preallocated numpy arrays, uniform sampling, a lossless state for checkpoints.

Rows hold (features, action, reward, next features, terminal). `terminal` is 1 only when the
episode ended because the ant fell (a true end: no bootstrap); a time-limit end is not a terminal,
so such a transition still bootstraps from its next state. Next features carry the same commanded
direction as the transition itself: each direction is a goal, and Q(s, a, d) bootstraps under d.
"""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    """A ring buffer of `capacity` transitions (oldest overwritten first)."""

    FIELDS = ("obs", "action", "reward", "next_obs", "terminal")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminal = np.zeros(capacity, np.float32)
        self.size = 0  # rows filled
        self.pos = 0  # next row to write

    def add(
        self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, terminal: bool
    ) -> None:
        i = self.pos
        self.obs[i] = obs
        self.action[i] = action
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.terminal[i] = float(terminal)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`batch_size` rows drawn uniformly with replacement (one fancy-index per array)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        return {k: getattr(self, k)[idx] for k in self.FIELDS}

    # -- checkpoints: only the filled rows, as plain arrays (no pickle) ---------------------------
    def state_dict(self) -> dict[str, np.ndarray | int]:
        n = self.size
        out: dict[str, np.ndarray | int] = {k: getattr(self, k)[:n].copy() for k in self.FIELDS}
        out.update(size=n, pos=self.pos, capacity=self.capacity)
        return out

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"replay capacity {state['capacity']} in the checkpoint, {self.capacity} configured"
            )
        n = int(state["size"])
        for k in self.FIELDS:
            arr = np.asarray(state[k])
            if arr.shape[0] != n or arr.shape[1:] != getattr(self, k).shape[1:]:
                raise ValueError(f"replay field {k!r}: shape {arr.shape} does not match size {n}")
            getattr(self, k)[:n] = arr
        self.size = n
        self.pos = int(state["pos"])
