"""Strict checks of a bench YAML's shape: unknown keys, duplicates, names that become paths.

A typo (`overides:`, `colect:`) used to be ignored, so a bench ran without the setting it was
asked for; a duplicate dataset name ran one job and showed two identical rows; a `name: ../../x`
wrote outside the results root. Each check raises ValueError naming the file and the field.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


def check_keys(raw: Mapping[str, Any], known: Iterable[str], where: str) -> None:
    """Refuse keys of `raw` that are not in `known`, naming each and listing the known ones."""
    known = set(known)
    bad = sorted(str(k) for k in raw if k not in known)
    if bad:
        plural = "s" if len(bad) > 1 else ""
        raise ValueError(f"{where}: unknown field{plural} {bad} (known: {sorted(known)})")


def check_unique(values: Iterable[Any], what: str, where: str) -> None:
    """Refuse a list with repeated entries (seeds, dataset names): one job would run for two rows."""
    seen: set[Any] = set()
    dup = []
    for v in values:
        if v in seen and v not in dup:
            dup.append(v)
        seen.add(v)
    if dup:
        raise ValueError(f"{where}: duplicate {what} {dup}")


def check_component(value: str, field: str, where: str) -> str:
    """`value` must be one plain path component: it names a directory (results/<name>/,
    runs/<dataset>/<label>/), so no separator, no '..', no leading '.' or blank."""
    blank = not value.strip() or value != value.strip()
    if blank or value.startswith(".") or any(c in value for c in "/\\\0"):
        raise ValueError(
            f"{where}: {field} {value!r} must be one plain name (no '/', no leading '.'): it names a "
            "directory under the results root"
        )
    return value


def mapping(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(value).__name__}")
    return value


def items(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise ValueError(f"{where}: expected a list, got {type(value).__name__}")
    return value
