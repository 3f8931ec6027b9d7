"""Time budgets (`tdsg train --minutes M`): how a run spends M minutes of compute over its stages.

`TimeBudget` is what the caller asks for; `BudgetClock` is the run's bookkeeping of it (the
trainer's, and what a checkpoint keeps: `clock_used`, `clock_stage0`, `clock_allot`,
`stage_steps`). Each gradient stage gets its share (`time_shares`: the agent module's
`TIME_SHARES`, a single gradient stage all of it) of the budget that remains when it starts, so
one-shot stages and overruns are absorbed by the later stages and the run ends within one step of
M. Without a budget the clock only records each stage's configured step count.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

CLOCKS = ("cpu", "wall")
# Under a time budget a stage's step count becomes a cap of this many times its configured steps.
TIME_STEP_CAP = 1000


@dataclass(frozen=True)
class TimeBudget:
    """Train for a fixed amount of compute instead of fixed step counts (equal-compute comparisons)."""

    minutes: float  # the whole run: every stage, one-shot stages included
    clock: str = "cpu"  # "cpu": this process's CPU time (all threads); "wall": elapsed time

    def __post_init__(self) -> None:
        if not (0 < self.minutes < float("inf")):  # inf: the first stage would never end
            raise ValueError(f"time budget: minutes must be a finite number > 0, got {self.minutes!r}")
        if self.clock not in CLOCKS:
            raise ValueError(f"time budget: clock must be one of {CLOCKS}, got {self.clock!r}")

    def now(self) -> float:
        return time.process_time() if self.clock == "cpu" else time.perf_counter()


def stage_shares(agent: Any, names: list[str]) -> dict[str, float]:
    """Each named gradient stage's share of a run's compute, normalised to sum 1: the agent's
    TIME_SHARES over the stages it trains (a single stage gets all of it). One split for both
    budgets: a time budget's seconds (`time_shares`) and a calibrated budget's work
    (experiments.rates.budget_steps), so the two give each stage the same part of the run."""
    if len(names) == 1:
        return {names[0]: 1.0}
    shares = dict(getattr(agent, "TIME_SHARES", {}))
    if any(shares.get(n, 0) <= 0 for n in names):
        raise ValueError(f"{agent.__name__}.TIME_SHARES must give every gradient stage {names} a share > 0")
    total = sum(shares[n] for n in names)
    return {n: shares[n] / total for n in names}


def time_shares(agent: Any, stages: list[Any]) -> dict[str, float]:
    """Each gradient stage's share of a time budget (`stage_shares` over the stages with steps)."""
    return stage_shares(agent, [s.name for s in stages if s.steps > 0])


@dataclass
class BudgetClock:
    """A run's budget bookkeeping: seconds used, the current stage's start and allotment, and the
    steps each stage got (under no budget: the configured step counts, so global steps still add up)."""

    budget: TimeBudget | None
    stage_steps: list[int]  # steps each stage got so far (budget) or its configured steps
    shares: dict[str, float] = field(default_factory=dict)  # gradient stage -> share (time_shares)
    used: float = 0.0  # budget seconds spent so far
    stage0: float = 0.0  # `used` when the current stage began
    allot: float = 0.0  # the current stage's allotment, seconds
    _tick: float = 0.0  # the budget clock's reading when `used` was last brought up to date

    @classmethod
    def for_stages(cls, budget: TimeBudget | None, agent: Any, stages: list[Any]) -> BudgetClock:
        shares = time_shares(agent, stages) if budget else {}
        steps = [0] * len(stages) if budget else [s.steps for s in stages]
        return cls(budget, steps, shares)

    def start(self) -> None:
        """Start counting: time before this call (setup, a checkpoint's restore) is not spent."""
        self._tick = self.budget.now() if self.budget else 0.0

    def cap(self, steps: int) -> int:
        """A stage's step limit: its configured steps, or under a budget a cap far above them."""
        return steps * (TIME_STEP_CAP if self.budget else 1)

    def offset(self, i: int) -> int:
        """Global step at the start of stage i (the steps the earlier stages got)."""
        return int(sum(self.stage_steps[:i]))

    def spend(self) -> float:
        """Add the clock time since the last call to the budget used; returns the total used."""
        if self.budget:
            now = self.budget.now()
            self.used += now - self._tick
            self._tick = now
        return self.used

    def begin_stage(self, name: str, later: list[str]) -> None:
        """Stage `name` starts: its allotment is its share of what is left for it and the stages
        after it (`later`, itself included)."""
        assert self.budget is not None
        rest = sum(self.shares.get(n, 0.0) for n in later)
        self.stage0 = self.spend()
        self.allot = (self.budget.minutes * 60 - self.stage0) * self.shares[name] / rest

    def stage_over(self) -> bool:
        """The current stage has used its allotment (always False without a budget)."""
        return bool(self.budget) and self.spend() - self.stage0 >= self.allot

    def stage_summary(self) -> dict[str, Any]:
        """stages.json's clock fields of the stage just ended ({} without a budget)."""
        if not self.budget:
            return {}
        return {"clock": self.budget.clock, "clock_s": round(self.spend() - self.stage0, 3),
                "allot_s": round(self.allot, 3)}  # fmt: skip
