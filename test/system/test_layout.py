"""The package layout as a map (docs/INTERFACES.md): no import cycles, dependencies one way, small modules.

Read from the source with `ast` (nothing is imported), so the checks see lazy imports inside
functions too: a cycle hidden in a function body is still a cycle in the design.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("tdsg_learning", "tdsg_ros")
# A module longer than this says why at the top of its docstring ("Long module: ...").
MAX_LINES = 400
# A function longer than this is split along its stages (issue 26: readable in one sitting).
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            rel = path.relative_to(REPO).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """Project modules `name` imports (`from a.b import c` counts a.b.c when c is a module)."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for t in targets:
            # The deepest project module the dotted name refers to.
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, name, modules) for name, path in modules.items()}


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state and (c := visit(m)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_cycle_finder_finds_a_cycle():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycles():
    cycle = _find_cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


# (importer prefix, forbidden prefixes): the layers of INTERFACES.md, dependencies pointing down only.
_ROS_LAYERS = ["tdsg_ros.topics", "tdsg_ros.bag", "tdsg_ros.nodes", "tdsg_ros.system", "tdsg_ros.pipeline",
               "tdsg_ros.cli"]  # fmt: skip
# The trainer is handed an agent module; the agents import training (presets, rundir, updates), so
# the training package must not import them back (tdsg_learning.agents is the registry).
LAYER_RULES = [("tdsg_learning", ("tdsg_ros",)), ("tdsg_learning.training", ("tdsg_learning.agents",))] + [
    (layer, tuple(_ROS_LAYERS[i + 1 :])) for i, layer in enumerate(_ROS_LAYERS[:-1])
]


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


@pytest.mark.parametrize(("importer", "forbidden"), LAYER_RULES, ids=[r[0] for r in LAYER_RULES])
def test_dependencies_point_one_way(importer: str, forbidden: tuple[str, ...]):
    bad = [
        f"{n} imports {m}"
        for n, deps in _graph().items()
        if _under(n, importer)
        for m in sorted(deps)
        if any(_under(m, f) for f in forbidden)
    ]
    assert not bad, "\n".join(bad)


def test_long_modules_say_why():
    long = []
    for name, path in _modules().items():
        n = len(path.read_text().splitlines())
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        if n > MAX_LINES and "Long module:" not in doc:
            long.append(f"{name} ({n} lines)")
    assert not long, "modules over 400 lines without a 'Long module:' reason: " + ", ".join(long)


def _long_functions(source: str, limit: int) -> list[str]:
    return [
        f"{node.name} (line {node.lineno}, {node.end_lineno - node.lineno + 1} lines)"
        for node in ast.walk(ast.parse(source))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > limit
    ]


def test_long_function_finder_finds_one():
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    assert _long_functions(f"def long():\n{body}", MAX_FUNCTION_LINES) == [
        f"long (line 1, {MAX_FUNCTION_LINES + 1} lines)"
    ]
    assert _long_functions("def short():\n    return 1\n", MAX_FUNCTION_LINES) == []


def test_no_function_over_80_lines():
    long = [
        f"{name}.{fn}"
        for name, path in _modules().items()
        for fn in _long_functions(path.read_text(), MAX_FUNCTION_LINES)
    ]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: " + ", ".join(long)


# Sub-packages (tdsg_learning.agents, tdsg_ros.bag, ...; a top-level module is its own) must not
# import each other in a loop either: the module-level cycle test cannot see a loop that goes
# through different modules of the same two packages (a -> b.x, b.y -> a).
def _package_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def _package_edges() -> dict[tuple[str, str], list[str]]:
    """(importer package, imported package) -> the module imports that make that edge."""
    edges: dict[tuple[str, str], list[str]] = {}
    for n, deps in _graph().items():
        for m in sorted(deps):
            a, b = _package_of(n), _package_of(m)
            if a != b:
                edges.setdefault((a, b), []).append(f"{n} imports {m}")
    return edges


def _package_loops(edges: dict[tuple[str, str], list[str]]) -> list[set[str]]:
    """The sets of packages that import each other in a loop (strongly connected, > 1 package)."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())

    def reach(start: str) -> set[str]:
        seen, todo = {start}, [start]
        while todo:
            for m in graph[todo.pop()] - seen:
                seen.add(m)
                todo.append(m)
        return seen

    reached = {p: reach(p) for p in graph}
    loops: list[set[str]] = []
    for p in sorted(graph):
        loop = {q for q in reached[p] if p in reached[q]}
        if len(loop) > 1 and loop not in loops:
            loops.append(loop)
    return loops


def _describe(loop: set[str], edges: dict[tuple[str, str], list[str]]) -> str:
    lines = [f"loop between {', '.join(sorted(loop))}:"]
    for (a, b), why in sorted(edges.items()):
        if a in loop and b in loop:
            lines += [f"  {a} -> {b}: " + "; ".join(why)]
    return "\n".join(lines)


def test_package_loop_finder_finds_a_loop():
    edges = {("p.a", "p.b"): ["p.a.x imports p.b.y"], ("p.b", "p.a"): ["p.b.z imports p.a"]}
    edges[("p.c", "p.a")] = ["p.c imports p.a"]  # into the loop, not part of it
    assert _package_loops(edges) == [{"p.a", "p.b"}]
    assert _package_loops({("p.a", "p.b"): [], ("p.c", "p.a"): []}) == []


def test_no_loops_between_sub_packages():
    edges = _package_edges()
    loops = _package_loops(edges)
    assert not loops, "\n".join(_describe(loop, edges) for loop in loops)
