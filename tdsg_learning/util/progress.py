"""Progress for long jobs: a tqdm bar on a terminal, periodic one-line reports on a pipe or file.

Long jobs (collection, training, benchmarks) usually run in the background with their output in a
log. tqdm redraws its bar with carriage returns many times a second; in a file each redraw is
kept, and a 1M-step collection left thousands of bar frames in its log. So `bar()` gives tqdm only
when the stream is a terminal; otherwise a `LineProgress` that writes one plain line when at least
`every_s` seconds (10) have passed or another `every_frac` (5%) of the total is done, and one
final line on close. Both offer the part of tqdm's interface this project uses: `update`,
`set_postfix`, `set_postfix_str`, `write`, `close`, iteration and the `with` statement.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from types import TracebackType
from typing import IO, Any

EVERY_S = 10.0  # a line at least this often (seconds) while the job advances ...
EVERY_FRAC = 0.05  # ... and whenever another 5% of the total is done


def _is_tty(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or file-like object without isatty
        return False


def _fmt(value: float, unit_scale: bool) -> str:
    if not unit_scale:
        return f"{value:.0f}" if float(value).is_integer() or abs(value) >= 100 else f"{value:.3g}"
    for prefix in ("", "k", "M", "G", "T"):
        if abs(value) < 1000:
            return f"{value:.3g}{prefix}"
        value /= 1000
    return f"{value:.3g}P"


class LineProgress:
    """tqdm's interface (the subset used here), reporting in whole lines for logs."""

    def __init__(
        self,
        iterable: Iterable[Any] | None = None,
        total: float | None = None,
        desc: str = "",
        unit: str = "it",
        initial: float = 0,
        unit_scale: bool = False,
        stream: IO[str] | None = None,
        every_s: float = EVERY_S,
        every_frac: float = EVERY_FRAC,
        clock: Any = time.monotonic,
    ) -> None:
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.total, self.desc, self.unit, self.unit_scale = total, desc, unit, unit_scale
        self.n = initial
        self.stream = stream if stream is not None else sys.stderr
        self.every_s, self.every_frac, self.clock = every_s, every_frac, clock
        self.postfix = ""
        self.lines = 0  # lines written (tests count them)
        self._t0 = self._last_t = clock()
        self._n0 = initial
        self._last_frac = self._frac()
        self._closed = False
        self._last_said: tuple[float, str] | None = None  # (count, postfix) of the last line

    def _frac(self) -> float:
        return self.n / self.total if self.total else 0.0

    def _line(self) -> str:
        done = f"{_fmt(self.n, self.unit_scale)}"
        if self.total:
            done += f"/{_fmt(self.total, self.unit_scale)} {self.unit} ({100 * self._frac():.0f}%)"
        else:
            done += f" {self.unit}"
        elapsed = self.clock() - self._t0
        rate = (self.n - self._n0) / elapsed if elapsed > 0 else 0.0
        text = f"{self.desc}: {done}, {elapsed:.0f} s, {_fmt(rate, self.unit_scale)} {self.unit}/s"
        return text + (f", {self.postfix}" if self.postfix else "")

    def _emit(self) -> None:
        print(self._line(), file=self.stream, flush=True)
        self.lines += 1
        self._last_t, self._last_frac = self.clock(), self._frac()
        self._last_said = (self.n, self.postfix)

    def update(self, n: float = 1) -> None:
        self.n += n
        due_time = self.clock() - self._last_t >= self.every_s
        due_frac = bool(self.total) and self._frac() - self._last_frac >= self.every_frac - 1e-12
        if due_time or due_frac:
            self._emit()

    def set_postfix(
        self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True, **kw: Any
    ) -> None:
        items = {**(ordered_dict or {}), **kw}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s

    def write(self, s: str) -> None:
        print(s, file=self.stream, flush=True)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._last_said != (self.n, self.postfix):  # the final count, unless just said
                self._emit()

    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("LineProgress: nothing to iterate (made without an iterable)")
        for item in self.iterable:
            yield item
            self.update(1)

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def bar(
    iterable: Iterable[Any] | None = None,
    *,
    enabled: bool = True,
    stream: IO[str] | None = None,
    **kw: Any,
) -> Any:
    """A progress reporter: tqdm on a terminal, `LineProgress` on anything else, silent if not enabled.

    `kw`: tqdm's (total, desc, unit, initial, unit_scale, ...); options only tqdm knows
    (dynamic_ncols, mininterval, smoothing) are dropped for line output."""
    stream = stream if stream is not None else sys.stderr
    if enabled and not _is_tty(stream):
        keep = ("total", "desc", "unit", "initial", "unit_scale")
        return LineProgress(iterable, stream=stream, **{k: v for k, v in kw.items() if k in keep})
    from tqdm import tqdm

    return tqdm(iterable, file=stream, disable=not enabled, **kw)
