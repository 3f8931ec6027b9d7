"""docs/INTERFACES.md (and the README, docs/*.md) name only paths, modules and functions that exist.

The contracts document drifts when code moves (it once placed bringup and ros_eval under
`tdsg_ros.nodes`). Every backticked reference is checked against the tree without importing it:
- repository paths (`tdsg_ros/bag/read.py`, `config/maps/office.yaml`, `configs/bench/*.yaml`,
  `agents/{gcbc,hiql}.py` under a package) must exist; a `<placeholder>` part is not checked;
- dotted names (`tdsg_ros.bag.write.BagWriter`, `tdsg_learning.envs.make(...)`) must be a module
  of the two packages followed by names that module (or a class in it) defines;
- a short form `module.name` (`hot_spin.HotSpinner`, `bringup.start`), when `module` is one of
  the packages' module files (not a package: `data.h` is a variable), must name something one of
  those modules defines; file names (`config.json`, `anchors.npz`) are not module references;
- `.sibling` right after a dotted module in the same backtick run of a line names a sibling module.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("tdsg_ros", "tdsg_learning")
ROOTS = ("tdsg_ros", "tdsg_learning", "test", "benchmarks", "config", "configs", "tools", "launch", "docs",
         "experts", "resource", ".ci")  # fmt: skip
DOCS = [REPO / p for p in ("docs/INTERFACES.md", "README.md", "docs/performance.md", "docs/scaling.md",
                           "docs/antmaze.md", "docs/reference.md", "docs/results/README.md",
                           "docs/reliability.md", "docs/cameras.md", "docs/learner-options.md")]  # fmt: skip
TICKED = re.compile(r"`([^`\n]+)`")
FILE_SUFFIXES = tuple(f".{x}" for x in "py json npz log yaml csv md pt png gif txt mcap html".split())


def _module_file(dotted: str) -> Path | None:
    base = REPO.joinpath(*dotted.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


@functools.cache
def _defined(path: Path) -> frozenset[str]:
    """Names a module defines: top-level functions, classes, assignments, imports, and class members."""
    names: set[str] = set()
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                for n in ast.walk(t):
                    if isinstance(n, ast.Name):
                        names.add(n.id)
                    elif isinstance(n, ast.Attribute) and getattr(n.value, "id", None) == "self":
                        names.add(n.attr)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return frozenset(names)


@functools.cache
def _modules_by_basename() -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for pkg in PACKAGES:
        for f in (REPO / pkg).rglob("*.py"):
            dotted = ".".join(f.relative_to(REPO).with_suffix("").parts)
            if f.name == "__init__.py":  # a package: its name is as often a variable (`data.h`)
                continue
            found.setdefault(dotted.rsplit(".", 1)[-1], []).append(dotted)
    return found


def check_dotted(ref: str) -> str | None:
    """None when `ref` (pkg.module[.Name...]) resolves, else why not."""
    parts = ref.split(".")
    for cut in range(len(parts), 0, -1):
        module = _module_file(".".join(parts[:cut]))
        if module is not None:
            rest = parts[cut:]
            if rest and rest[0] not in _defined(module):
                return f"{'.'.join(parts[:cut])} defines no {rest[0]}"
            return None
    return f"no module {ref}"


def check_short(ref: str) -> str | None:
    """`module.name` with `module` a basename of the packages' modules; None when not such a form."""
    parts = ref.split(".")
    mods = _modules_by_basename()
    for cut in range(len(parts) - 1, 0, -1):
        tail = ".".join(parts[:cut])
        owners = [m for ms in mods.values() for m in ms if m == tail or m.endswith("." + tail)]
        if owners:
            name = parts[cut]
            if any(name in _defined(_module_file(m)) or _module_file(f"{m}.{name}") for m in owners):
                return None
            return f"none of {owners} defines {name}"
    return None


def _expand_braces(text: str) -> list[str]:
    m = re.search(r"\{([^{}]*)\}", text)
    if not m:
        return [text]
    before, after = text[: m.start()], text[m.end() :]
    return [x for alt in m.group(1).split(",") for x in _expand_braces(before + alt + after)]


def check_path(ref: str, line_pkg: str | None) -> str | None:
    ref = ref.split(" ")[0].rstrip(":,")
    first = ref.split("/")[0]
    if first not in ROOTS:
        if line_pkg and (REPO / line_pkg / first).is_dir():  # `agents/hiql.py` in a line about tdsg_learning
            ref = f"{line_pkg}/{ref}"
        else:
            return None
    for path in _expand_braces(ref):
        path = re.split(r"<|\[", path)[0]  # up to the first placeholder
        if "*" in path:
            if not list(REPO.glob(path)):
                return f"{path} matches nothing"
        elif path and not (REPO / path).exists():
            return f"{path} does not exist"
    return None


def problems(text: str) -> list[str]:
    found = []
    for lineno, line in enumerate(text.splitlines(), 1):
        last_module: str | None = None
        line_pkg = next((p for p in PACKAGES if p in line), None)
        for raw in TICKED.findall(line):
            ref = raw.strip()
            head = re.split(r"[\s(\[=]", ref, maxsplit=1)[0].rstrip(",:;")
            why = None
            if "/" in head and not head.startswith(("/", "~", "-", ".", "RUN/", "runs/", "results/")):
                why = check_path(ref, line_pkg)
            elif head.startswith(tuple(p + "." for p in PACKAGES)) or head in PACKAGES:
                why = check_dotted(head)
                if why is None and _module_file(head):
                    last_module = head
            elif re.fullmatch(r"\.[a-z_]+", head) and last_module:
                sibling = last_module.rsplit(".", 1)[0] + head
                why = None if _module_file(sibling) else f"no module {sibling}"
            elif re.fullmatch(r"[a-z_]+(\.[A-Za-z_]\w*)+", head) and not head.endswith(FILE_SUFFIXES):
                why = check_short(head)
            if why:
                found.append(f"{lineno}: `{raw}`: {why}")
    return found


def test_docs_name_only_what_exists() -> None:
    for doc in DOCS:
        bad = problems(doc.read_text())
        assert not bad, f"{doc.relative_to(REPO)} names what the tree lacks:\n" + "\n".join(bad)


def test_the_checker_reports_drift() -> None:
    """The same checks on lines that name moved or missing things (the drift the doc once had)."""
    text = "\n".join([
        "## ROS nodes (`tdsg_ros.nodes.sim_bridge`, `.planner`, `.bringup`)",
        "`tdsg_ros.bag.write.NoSuchWriter(path)` and `tdsg_learning/agents/nosuch.py`",
        "`hot_spin.NoSpinner` and `configs/bench/*.nosuch`",
        "in tdsg_learning: `agents/{gcbc,nosuch}.py`",
    ])  # fmt: skip
    bad = problems(text)
    assert [b.split(":")[0] for b in bad] == ["1", "2", "2", "3", "3", "4"], bad
    assert "no module tdsg_ros.nodes.bringup" in bad[0]
    assert problems("`tdsg_ros.system.bringup`, `.ros_eval`, `tdsg_ros.bag.write.BagWriter(path)`") == []
