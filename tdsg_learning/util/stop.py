"""Signals turned into a stop request that a loop checks between two iterations.

A signal raised as an exception can land anywhere, inside a C extension's call too (rclpy then
reports pybind's "Unable to convert call argument" instead of KeyboardInterrupt). A flag read
between iterations stops the loop at a clean point.
"""

from __future__ import annotations

import signal
import threading
from typing import Any


class StopRequest:
    """The first of `signals` sets `signal` (its name) and restores the previous handlers, so a
    second one acts as usual (KeyboardInterrupt / termination); with `ignore_repeats` later ones
    are ignored instead, until `restore()` (a process that is already stopping, e.g. a node
    whose Ctrl-C reached it twice). Main thread only: elsewhere `install` does nothing and the
    signals keep their handlers."""

    def __init__(
        self,
        signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM),
        ignore_repeats: bool = False,
    ) -> None:
        self.signals = signals
        self.ignore_repeats = ignore_repeats
        self.signal: str | None = None  # "SIGINT" / "SIGTERM" once one arrived
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is None:
            self.signal = signal.Signals(signum).name
        if not self.ignore_repeats:
            self.restore()  # the next one is not caught

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.signals}

    def restore(self) -> None:
        for s, handler in self._previous.items():
            if handler is None:  # installed outside Python (e.g. rclpy's): Python's own default
                handler = signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL
            signal.signal(s, handler)
        self._previous = {}
