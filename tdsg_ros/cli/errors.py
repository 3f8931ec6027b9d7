"""One line per failure: how every `tdsg` subcommand reports bad input and unexpected errors.

Bad input (a file, field, topic or parameter that is wrong) exits 2 with one line that names
it; anything else that escapes a subcommand exits 1 with one line and a hint to rerun with
`--debug` (which lets the traceback through). Kept free of heavy imports.
"""

from __future__ import annotations

import sys

DEBUG_HINT = "run with --debug for the traceback"
DEBUG = False  # set by `tdsg --debug`: `fail` re-raises, so the traceback shows


def check_min(*flags: tuple[str, int | None, int]) -> None:
    """ValueError `FLAG VALUE: must be >= LO` for the first (flag, value, lo) below its minimum."""
    for flag, value, lo in flags:
        if value is not None and value < lo:
            raise ValueError(f"{flag} {value}: must be >= {lo}")


def one_line(text: object) -> str:
    """`text` on one line: multi-line messages (YAML, torch) joined with ' | '."""
    lines = [ln.strip() for ln in str(text).strip().splitlines() if ln.strip()]
    return " | ".join(lines)


def message(exc: BaseException) -> str:
    """The readable part of an exception (KeyError's quotes dropped, OSError's path kept)."""
    if isinstance(exc, KeyError) and exc.args:
        return one_line(exc.args[0])
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        return one_line(f"{exc.filename}: {exc.strerror}")
    return one_line(exc) or type(exc).__name__


def is_bad_input(exc: BaseException) -> bool:
    """Errors that describe the user's input (exit 2) rather than a bug (exit 1)."""
    if isinstance(exc, ValueError | KeyError | OSError):
        return True
    # The bag reader's and converter's own types (not imported here: they pull in numpy).
    return type(exc).__name__ in ("BagError", "ConvertError", "StartupError")


def fail(prog: str, exc: BaseException | str) -> int:
    """Print `prog: error: <one line>` to stderr; 2 (bad input). With --debug, re-raise instead."""
    if DEBUG and isinstance(exc, BaseException):
        raise exc
    text = exc if isinstance(exc, str) else message(exc)
    print(f"{prog}: error: {one_line(text)}", file=sys.stderr, flush=True)
    return 2


def unexpected(prog: str, exc: BaseException) -> int:
    """The top-level handler's line for an exception no subcommand handled."""
    code = 2 if is_bad_input(exc) else 1
    kind = "" if code == 2 else f"{type(exc).__name__}: "
    print(f"{prog}: error: {kind}{message(exc)} ({DEBUG_HINT})", file=sys.stderr, flush=True)
    return code
