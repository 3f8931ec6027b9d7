"""Batch sampling on the training device: goal samplers and TD-aware subgoal sampling (Alg. 1).

The whole dataset lives on the training device as tensors and every batch is
drawn with torch indexing from one `torch.Generator`, so the inner loop does
no host↔device copies and a checkpointed generator state reproduces the
exact batch sequence after `--resume`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def trajectory_ends(terminals: np.ndarray) -> np.ndarray:
    """For every index, the index of the last state of its trajectory.

    A dataset whose last step is not marked terminal is treated as if it were
    (the final trajectory ends at the end of the arrays).
    """
    term = np.asarray(terminals).astype(bool).copy()
    if term.size == 0:
        raise ValueError("dataset is empty")
    term[-1] = True
    end_positions = np.flatnonzero(term)
    # searchsorted finds, for each index, the first terminal at or after it.
    return end_positions[np.searchsorted(end_positions, np.arange(term.size), side="left")]


@dataclass
class GoalMix:
    """Probabilities of the three goal sources (they must sum to 1)."""

    p_current: float  # the state itself (success at once)
    p_trajectory: float  # a later state of the same trajectory
    p_random: float  # a uniformly random dataset state
    geometric: bool = (
        True  # trajectory goals at a Geom(1 − γ) offset; False: uniform over the rest of the trajectory
    )

    def __post_init__(self) -> None:
        total = self.p_current + self.p_trajectory + self.p_random
        if abs(total - 1.0) > 1e-6 or min(self.p_current, self.p_trajectory, self.p_random) < 0:
            raise ValueError(f"goal probabilities must be ≥ 0 and sum to 1, got {self}")


class GCDataset:
    """A goal-conditioned offline dataset held as tensors on `device`.

    Transitions (s_t, a_t, s_{t+1}) are drawn from indices that are not the
    last state of their trajectory; goals may be any state.
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        terminals: np.ndarray,
        device: str | torch.device = "cpu",
        seed: int = 0,
        images: np.ndarray | None = None,
    ) -> None:
        observations = np.asarray(observations, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        terminals = np.asarray(terminals)
        n = observations.shape[0]
        if observations.ndim != 2 or actions.ndim != 2 or actions.shape[0] != n or terminals.shape != (n,):
            raise ValueError(
                "dataset arrays disagree: observations "
                f"{observations.shape}, actions {actions.shape}, terminals {terminals.shape}"
            )
        if not np.isfinite(observations).all() or not np.isfinite(actions).all():
            raise ValueError("dataset has non-finite observations or actions")
        if images is not None and (images.dtype != np.uint8 or images.ndim != 4 or images.shape[0] != n):
            got = f"{images.dtype} {images.shape}"
            raise ValueError(f"dataset images must be uint8 [N={n}, H, W, C], got {got}")
        self.device = torch.device(device)
        self.size = n
        # Camera frames uint8 [N, H, W, C] as the dataset holds them (a read-only memory map of the .npz,
        # dataset.load): never copied whole, onto the device or to float; `frames` gathers a batch.
        self.images = images
        self.image_shape: tuple[int, ...] | None = None if images is None else tuple(images.shape[1:])
        self.obs_dim = observations.shape[1]
        self.act_dim = actions.shape[1]
        ends = trajectory_ends(terminals)
        valid = np.flatnonzero(np.arange(n) < ends)
        if valid.size == 0:
            raise ValueError("dataset has no transitions (every trajectory has a single state)")
        self.observations = torch.as_tensor(observations, device=self.device)
        self.actions = torch.as_tensor(actions, device=self.device)
        self.ends = torch.as_tensor(ends, dtype=torch.int64, device=self.device)
        self.valid = torch.as_tensor(valid, dtype=torch.int64, device=self.device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        # TD states ψ(s) for every dataset state, set once ψ is trained (stage "precompute_h").
        self.h: torch.Tensor | None = None
        # Set by the trainer when the observations above are normalised (data.normalization.ObsStats);
        # stages that write observations to files use it to write them raw.
        self.obs_stats = None

    def raw_observations(self, idx: torch.Tensor | np.ndarray) -> np.ndarray:
        """Observations at idx as numpy float32, in the dataset's own units (undoing obs_stats)."""
        x = self.observations[torch.as_tensor(idx, device=self.device)].cpu().numpy()
        return x if self.obs_stats is None else self.obs_stats.denormalize(x)

    # -- random primitives (all through self.generator) -------------------------------------------
    def _rand(self, n: int) -> torch.Tensor:
        return torch.rand(n, generator=self.generator, device=self.device)

    def _randint(self, high: int | torch.Tensor, n: int) -> torch.Tensor:
        if isinstance(high, torch.Tensor):
            return (self._rand(n) * high).long().clamp(max=high - 1)
        return torch.randint(0, high, (n,), generator=self.generator, device=self.device)

    # -- samplers -------------------------------------------------------------------------------------
    def sample_indices(self, batch_size: int) -> torch.Tensor:
        """Uniform transition indices t (s_{t+1} = t + 1 is in the same trajectory)."""
        return self.valid[self._randint(self.valid.numel(), batch_size)]

    def sample_random_states(self, batch_size: int) -> torch.Tensor:
        """Uniform indices over all dataset states."""
        return self._randint(self.size, batch_size)

    def future_indices(self, idx: torch.Tensor, geometric: bool, discount: float) -> torch.Tensor:
        """A later state of idx's trajectory: offset ~ Geom(1 − γ) (≥ 1) capped at the end, or uniform."""
        ends = self.ends[idx]
        if geometric:
            offsets = torch.empty(idx.numel(), device=self.device).geometric_(
                1.0 - discount, generator=self.generator
            )
            return torch.minimum(idx + offsets.long(), ends)
        span = (ends - idx).clamp(min=1)
        return torch.minimum(idx + 1 + self._randint(span, idx.numel()), ends)

    def sample_goals(self, idx: torch.Tensor, mix: GoalMix, discount: float) -> torch.Tensor:
        """Goal indices mixing current / same-trajectory future / random states (§7.1)."""
        n = idx.numel()
        future = self.future_indices(idx, mix.geometric, discount)
        random = self.sample_random_states(n)
        u = self._rand(n)
        goal = torch.where(u < mix.p_current + mix.p_trajectory, future, random)
        return torch.where(u < mix.p_current, idx, goal)

    def fixed_step_subgoals(self, idx: torch.Tensor, steps: int) -> torch.Tensor:
        """The fixed c-step subgoal s_{t+c} (capped at the trajectory end): the ablation fallback."""
        return torch.minimum(idx + steps, self.ends[idx])

    def uniform_directions(self, n: int, dim: int) -> torch.Tensor:
        """Unit vectors uniform on the sphere S^{dim−1} (Table 4's "uniform" strategy)."""
        v = torch.randn(n, dim, generator=self.generator, device=self.device)
        return v / v.norm(dim=-1, keepdim=True).clamp(min=1e-12)

    # -- camera frames (datasets with `images`) ---------------------------------------------------------
    def frames(self, idx: torch.Tensor) -> torch.Tensor:
        """The frames of dataset states idx: uint8 [B, H, W, C] on the training device (read from the
        memory map per batch, so resident memory does not grow with the dataset)."""
        if self.images is None:
            raise ValueError("this dataset has no images (convert the bag with config/bag_map_camera.yaml)")
        rows = idx.cpu().numpy()
        return torch.from_numpy(np.ascontiguousarray(self.images[rows])).to(self.device)

    def crop_offsets(self, n: int, pad: int) -> torch.Tensor:
        """Random-crop offsets [n, 2] in [0, 2 * pad] for `nn.cnn.crop`, from this dataset's generator (a
        resumed run replays the same crops)."""
        return torch.randint(0, 2 * pad + 1, (n, 2), generator=self.generator, device=self.device)

    # -- checkpointing --------------------------------------------------------------------------------
    def rng_state(self) -> torch.Tensor:
        return self.generator.get_state()

    def set_rng_state(self, state: torch.Tensor) -> None:
        self.generator.set_state(state)


@dataclass
class SubgoalStats:
    """How the TD-aware candidate table turned out."""

    states_with_candidate: float  # fraction of transition states with ≥ 1 later state inside the window
    mean_candidates: float  # mean number of in-window candidates per state that has any
    pairs: int  # total (state, subgoal) pairs stored


SUPER_ROWS = 1 << 16  # states whose in-window pairs are gathered together (bounds kept allocations)


class TDSubgoalSampler:
    """Alg. 1: for s_t, a later state s_j of the same trajectory with d_min < ‖h_j − h_t‖ < d_max.

    The candidates of every state are found once, in vectorised blocks of
    states that each read their rows and the `max_offset` rows after them once
    for all offsets, and kept as a compressed table (state →
    list of in-window offsets); a batch then picks one candidate per state
    uniformly with a single gather. States with no in-window later state fall
    back to the later state whose distance is nearest to the window (and a
    trajectory's last state to itself); `inside` reports which samples did.

    offsets=None considers every later state up to `max_offset` steps ahead
    (None: to the trajectory end), which is the paper's Alg. 1. A tuple of
    offsets is the authors' code variant (e.g. (20, 40, 60, 80, 100) with a
    window d ± 5).
    """

    def __init__(
        self,
        data: GCDataset,
        h: torch.Tensor,
        d_min: float,
        d_max: float,
        max_offset: int | None = None,
        offsets: tuple[int, ...] | None = None,
        chunk: int | None = None,  # states per vectorised block (None: sized from offsets x dim)
    ) -> None:
        if not d_min < d_max:
            raise ValueError(f"TD window needs d_min < d_max, got ({d_min}, {d_max})")
        self.data = data
        n = data.size
        idx_all = torch.arange(n, device=data.device)
        longest = int((data.ends - idx_all).max().item())
        if offsets is None:
            top = longest if max_offset is None else min(max_offset, longest)
            offset_list = list(range(1, top + 1))
        else:
            offset_list = sorted({int(o) for o in offsets if 0 < int(o) <= longest})
        states, offs, best_off = _window_table(h, data.ends, offset_list, d_min, d_max, chunk)
        counts = torch.bincount(states, minlength=n)
        self.counts = counts
        self.ptr = torch.cumsum(counts, 0) - counts  # start of each state's run in `offs`
        self.offsets = offs
        self.fallback = idx_all + best_off  # best_off = 0 for a trajectory's last state → itself
        valid = data.valid
        has = counts[valid] > 0
        self.stats = SubgoalStats(
            states_with_candidate=float(has.float().mean().item()),
            mean_candidates=float(counts[valid][has].float().mean().item()) if bool(has.any()) else 0.0,
            pairs=int(offs.numel()),
        )

    def sample(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Subgoal indices for states `idx` and a bool mask of those drawn from inside the window."""
        counts = self.counts[idx]
        inside = counts > 0
        pick = (self.data._rand(idx.numel()) * counts).long().clamp(min=0)
        pick = torch.minimum(pick, (counts - 1).clamp(min=0))
        pos = (self.ptr[idx] + pick).clamp(max=max(self.offsets.numel() - 1, 0))
        if self.offsets.numel():
            in_window = idx + self.offsets[pos].long()
        else:
            in_window = self.fallback[idx]
        return torch.where(inside, in_window, self.fallback[idx]), inside


def _window_table(
    h: torch.Tensor,
    ends: torch.Tensor,
    offset_list: list[int],
    d_min: float,
    d_max: float,
    chunk: int | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """TDSubgoalSampler's scan: every (state, offset) pair of one trajectory with d_min < ‖h_{t+o} − h_t‖
    < d_max, as (states int64, offsets int32) in dataset order, and each state's offset nearest the
    window (0, the state itself, when its trajectory has no later state)."""
    n, dev, dim = ends.shape[0], ends.device, h.shape[1]  # the dataset's size and device
    idx_all = torch.arange(n, device=dev)
    off_t = torch.tensor(offset_list, dtype=torch.int64, device=dev)
    top_off = offset_list[-1] if offset_list else 0
    contiguous = offset_list == list(range(1, top_off + 1))
    n_off = len(offset_list)
    if chunk is None:
        # [rows, dim, offsets] difference buffer of ~2M floats: big enough to amortise the
        # per-block overhead, small enough to stay near the cache.
        chunk = max(1, (1 << 21) // max(1, n_off * dim))
    super_rows = max(chunk, SUPER_ROWS)
    best_gap = torch.full((n,), float("inf"), device=dev)
    best_off = torch.zeros(n, dtype=torch.int64, device=dev)
    pair_states: list[torch.Tensor] = []
    pair_offsets: list[torch.Tensor] = []
    mid = 0.5 * (d_min + d_max)
    half = 0.5 * (d_max - d_min)
    # One difference buffer reused by every block, and in-window pairs kept only once per
    # super-block: a big temporary per block next to small kept tensors fragments glibc's
    # heap (a 1M-state run once held 16 GB that way).
    # Laid out [rows, offsets, dim] like the unfolded view below, so the subtraction streams.
    diff = torch.empty((min(chunk, n), n_off, dim), dtype=h.dtype, device=dev).permute(0, 2, 1)
    for slo in range(0, n if n_off else 0, super_rows):
        shi = min(slo + super_rows, n)
        in_window = torch.zeros((shi - slo, n_off), dtype=torch.bool, device=dev)
        for lo in range(slo, shi, chunk):
            hi = min(lo + chunk, shi)
            m = hi - lo
            # The block's rows and the `top_off` rows after them, read once for all offsets
            # (zero rows past the dataset end are masked out by `same` below).
            hb = h[lo : min(hi + top_off, n)]
            if hb.shape[0] < m + top_off:
                hb = torch.cat([hb, hb.new_zeros(m + top_off - hb.shape[0], dim)])
            win = hb.unfold(0, top_off + 1, 1)  # [m, dim, top_off + 1]: win[i, :, o] = h[lo + i + o]
            later = win[:, :, 1:] if contiguous else win[:, :, off_t]
            torch.sub(later, hb[:m, :, None], out=diff[:m])
            d = torch.linalg.vector_norm(diff[:m], dim=1)  # [m, offsets]
            same = (idx_all[lo:hi, None] + off_t[None, :]) <= ends[lo:hi, None]
            in_window[lo - slo : hi - slo] = same & (d > d_min) & (d < d_max)
            gap = torch.where(same, ((d - mid).abs() - half).clamp(min=0), float("inf"))
            # The first (smallest) offset nearest the window; none in the trajectory -> 0 (itself).
            arg = torch.argmin(gap, dim=1)
            nearest = gap.gather(1, arg[:, None]).squeeze(1)
            found = torch.isfinite(nearest)
            best_gap[lo:hi] = torch.where(found, nearest, best_gap[lo:hi])
            best_off[lo:hi] = torch.where(found, off_t[arg], best_off[lo:hi])
        rows, cols = torch.nonzero(in_window, as_tuple=True)  # row-major: states, then offsets
        if rows.numel():
            pair_states.append(rows + slo)
            pair_offsets.append(off_t[cols].to(torch.int32))
        del in_window, rows, cols
    if not pair_states:
        return (
            torch.zeros(0, dtype=torch.int64, device=dev),
            torch.zeros(0, dtype=torch.int32, device=dev),
            best_off,
        )
    # Already sorted: blocks and rows go in dataset order.
    return torch.cat(pair_states), torch.cat(pair_offsets), best_off
