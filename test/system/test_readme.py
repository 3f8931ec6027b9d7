"""Every command in README.md is one the tree accepts, and each names where it is exercised (issue 26).

What is checked, per command (fenced ```sh blocks; inline `tdsg ...`, `make ...` spans in prose):
- `tdsg ...` and `torchrun ... -m tdsg_ros.cli ...`: parsed by the real argument parsers
  (`tdsg_ros.cli.build_parser`, torch's torchrun parser): subcommands, flags, choices, required
  arguments. Inline spans are fragments, so only their subcommand and flags are checked.
- `make T`: T is a Makefile target.
- `ros2 run tdsg_ros EXE --ros-args -p NAME:=V`, `install/tdsg_ros/lib/tdsg_ros/EXE ...`: EXE is a
  console script of setup.py and every NAME a parameter its node declares.
- `ros2 launch tdsg_ros FILE NAME:=V`: FILE is in launch/ and declares every NAME.
- `rviz2 -d install/tdsg_ros/share/tdsg_ros/config/F`: F is in config/ (installed by setup.py).
Then every command's kind must have an entry in EXERCISED: the test file (or `make demo` stage)
that runs it, and a string that file must contain, so the map fails when a test is renamed.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
INSTALL_LIB = "install/tdsg_ros/lib/tdsg_ros/"

# kind -> (file that exercises it, a string that file contains). Where no test can run a command
# here (no ROS install, no GPU, no cluster), the entry is the test of what it relies on.
EXERCISED: dict[str, tuple[str, str]] = {
    "make demo": ("tdsg_ros/pipeline/demo.py", "def pipeline"),  # `make demo` = `tdsg demo`
    "make demo-fast": ("test/system/test_demo.py", '"demo", "--fast"'),
    "make test": (".ci/run", "make test"),
    "make test-all": ("Makefile", "test-all:"),
    "make bench": ("Makefile", "BENCHES ="),  # runs benchmarks/*.py; no test runs them all
    "make setup-cluster": ("test/learning/test_ray_backend.py", "(make setup-cluster)"),
    "make setup": (".ci/run", "make test"),  # `make test` runs `make setup` first, on a fresh clone
    "tdsg collect": ("test/bag/test_collect.py", '"collect"'),
    "tdsg bag info": ("test/system/test_demo_stages.py", '"bag", "info"'),
    "tdsg bag convert": ("test/bag/test_bag_convert.py", '"bag", "convert"'),
    "tdsg train": ("test/learning/test_train_pipeline.py", '"train"'),
    "tdsg eval": ("test/system/test_maps_cli.py", '"eval"'),
    "tdsg diagnose": ("test/learning/test_diagnose.py", '"diagnose"'),
    "tdsg bench": ("test/learning/test_experiments.py", "def test_bench_end_to_end_and_resume"),
    "tdsg bench --calibrate": ("test/learning/test_rates.py", '"bench", "--calibrate"'),
    "tdsg demo": ("test/system/test_demo_stages.py", '"antmaze-medium", expert'),
    "tdsg ros": ("test/system/test_ros_eval.py", '"ros", "up"'),
    "tdsg ros up": ("test/system/test_ros_eval.py", '"ros", "up"'),
    "tdsg ros eval": ("test/system/test_maps_cli.py", '"ros", "eval"'),
    "tdsg expert train": ("test/learning/test_expert.py", "def test_cli_train_and_eval_end_to_end"),
    "tdsg expert eval": ("test/learning/test_expert.py", "def test_cli_train_and_eval_end_to_end"),
    "torchrun": ("test/learning/test_ddp.py", "torchrun"),
    # ros2/rviz2 need a ROS install: test_package resolves the executables as `ros2 run` does and
    # starts one; the launch file's arguments are checked here against launch/tdsg.launch.py.
    "ros2 run": ("test/system/test_package.py", "def test_executables_resolve_like_ros2_run"),
    "ros2 launch": ("test/system/test_package.py", "launch.py"),
    "rviz2": ("test/system/test_package.py", "def test_executables_resolve_like_ros2_run"),
    "source": ("Makefile", "colcon build"),  # colcon writes install/setup.bash
    "installed executable": ("test/system/test_package.py", "def test_installed_node_starts_and_exits"),
}


def fenced_blocks(text: str) -> list[tuple[str, int, list[str]]]:
    """(info string, first line number, lines) of every ``` block."""
    blocks, info, start, body = [], None, 0, []
    for n, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            if info is None:
                info, start, body = line[3:].strip(), n + 1, []
            else:
                blocks.append((info, start, body))
                info = None
        elif info is not None:
            body.append(line)
    assert info is None, "README.md: a ``` block is not closed"
    return blocks


def shell_commands(text: str) -> list[tuple[int, str]]:
    """(line, command) of every command in ```sh blocks: comments dropped, `\\` lines joined."""
    out = []
    for info, start, body in fenced_blocks(text):
        if info != "sh":
            continue
        pending, first = "", 0
        for k, line in enumerate(body):
            line = re.sub(r"(^|\s)#.*$", "", line).rstrip()
            if not pending:
                first = start + k
            if line.endswith("\\"):
                pending += line[:-1] + " "
                continue
            for part in (pending + line).split("&&"):
                if part.strip():
                    out.append((first, part.strip()))
            pending = ""
    return out


def inline_commands(text: str) -> list[tuple[int, str]]:
    """(line, span) of inline code spans in prose that start a tdsg, make or installed command."""
    prose = "\n".join("" if b else ln for ln, b in zip(text.splitlines(), _in_block(text), strict=True))
    out = []
    for m in re.finditer(r"`([^`]+)`", prose):
        span = " ".join(m.group(1).split())
        if re.match(rf"(tdsg |make |{re.escape(INSTALL_LIB)}\w+ )", span):
            out.append((prose.count("\n", 0, m.start()) + 1, span))
    return out


def _in_block(text: str) -> list[bool]:
    inside, flags = False, []
    for line in text.splitlines():
        if line.startswith("```"):
            inside = not inside
            flags.append(True)
        else:
            flags.append(inside)
    return flags


def _tdsg_parser() -> argparse.ArgumentParser:
    from tdsg_ros.cli import build_parser

    return build_parser()


def _parse(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[argparse.Namespace | None, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            return parser.parse_args(argv), ""
        except SystemExit:
            return None, err.getvalue().strip() or "argparse exited"


def _subparser(parser: argparse.ArgumentParser, words: list[str]) -> tuple[argparse.ArgumentParser, list]:
    """The deepest subparser named by the leading words, and the words it leaves."""
    while words:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or words[0] not in subs[0].choices:
            break
        parser, words = subs[0].choices[words[0]], words[1:]
    return parser, words


def _kind_of_tdsg(argv: list[str]) -> str:
    parser, rest = _subparser(_tdsg_parser(), argv)
    return "tdsg " + " ".join(argv[: len(argv) - len(rest)])


def _console_scripts() -> set[str]:
    text = (REPO / "setup.py").read_text()
    return set(re.findall(r'"(\w+) = tdsg_ros\.[\w.]+:main"', text))


def _node_parameters(exe: str) -> set[str]:
    """Parameters the executable's node(s) declare: `declare(node, "name", ...)` and
    `declare_parameter("name", ...)` calls in its modules (the agent is planner + controller)."""
    modules = {"agent": ["planner", "controller"]}.get(exe, [exe])
    names: set[str] = set()
    for mod in modules:
        tree = ast.parse((REPO / "tdsg_ros" / "nodes" / f"{mod}.py").read_text())
        for call in (n for n in ast.walk(tree) if isinstance(n, ast.Call)):
            fname = getattr(call.func, "id", None) or getattr(call.func, "attr", "")
            consts = [a.value for a in call.args[:2] if isinstance(getattr(a, "value", None), str)]
            if fname == "declare" and len(call.args) >= 2 and consts:
                names.add(consts[-1] if len(consts) == 2 else consts[0])
            elif fname == "declare_parameter" and consts:
                names.add(consts[0])
            elif fname == "declare_frame_prefix":
                names.add("frame_prefix")
    return names


def _launch_arguments(launch: Path) -> set[str]:
    """Arguments a launch file declares: literal `DeclareLaunchArgument("name"` calls, and the
    `launch_plan.ARGUMENTS` table when the file declares its arguments from it (no `launch` import)."""
    text = launch.read_text()
    names = set(re.findall(r'DeclareLaunchArgument\(\s*"(\w+)"', text))
    if "launch_plan.ARGUMENTS" in text:
        from tdsg_ros.system import launch_plan

        names |= {a.name for a in launch_plan.ARGUMENTS}
    return names


def _ros_args(words: list[str]) -> list[str]:
    """The `-p NAME:=V` parameter names after --ros-args; anything but -p/-r is an error."""
    if not words:
        return []
    assert words[0] == "--ros-args", f"expected --ros-args, got {words}"
    names, k = [], 1
    while k < len(words):
        assert words[k] in ("-p", "-r") and k + 1 < len(words), f"bad --ros-args {words[k:]}"
        if words[k] == "-p":
            names.append(words[k + 1].split(":=", 1)[0])
        k += 2
    return names


def check(cmd: str, inline: bool = False) -> tuple[str, str | None]:
    """(kind, None when the command is one the tree accepts, else why not)."""
    words = shlex.split(cmd)
    head = words[0]
    if head in ("tdsg", ".venv/bin/tdsg"):
        argv = words[1:]
        kind = _kind_of_tdsg(argv)
        if kind == "tdsg bench" and "--calibrate" in argv:  # a mode of its own, with its own test
            kind = "tdsg bench --calibrate"
        if inline:  # a fragment in prose: its subcommand and flags, not a full command line
            parser, rest = _subparser(_tdsg_parser(), argv)
            known = set(parser._option_string_actions)
            bad = [w for w in rest if w.startswith("--") and w.split("=")[0] not in known]
            return kind, (f"{kind} has no option {bad}" if bad else None)
        _, err = _parse(_tdsg_parser(), argv)
        return kind, err or None
    if head == "torchrun":
        from torch.distributed.run import get_args_parser

        args, err = _parse(get_args_parser(), words[1:])
        if err:
            return "torchrun", err
        if not (args.module and args.training_script == "tdsg_ros.cli"):
            return "torchrun", "torchrun must run `-m tdsg_ros.cli`"
        return "torchrun", _parse(_tdsg_parser(), list(args.training_script_args))[1] or None
    if head == "make":
        targets = set(re.findall(r"^([\w.-]+)\s*:(?!=)", (REPO / "Makefile").read_text(), re.M))
        missing = [t for t in words[1:] if t not in targets]
        return f"make {' '.join(words[1:])}", (f"no Makefile target {missing}" if missing else None)
    if head == "ros2" and words[1:3] == ["run", "tdsg_ros"] or head.startswith(INSTALL_LIB):
        exe, rest = (words[3], words[4:]) if head == "ros2" else (head[len(INSTALL_LIB) :], words[1:])
        kind = "ros2 run" if head == "ros2" else "installed executable"
        if exe not in _console_scripts():
            return kind, f"no executable {exe} in setup.py"
        unknown = sorted(set(_ros_args(rest)) - _node_parameters(exe))
        return kind, (f"{exe} declares no parameter {unknown}" if unknown else None)
    if head == "ros2" and words[1:3] == ["launch", "tdsg_ros"]:
        launch = REPO / "launch" / words[3]
        if not launch.is_file():
            return "ros2 launch", f"no launch file {launch.name}"
        declared = _launch_arguments(launch)
        unknown = sorted({w.split(":=")[0] for w in words[4:]} - declared)
        return "ros2 launch", (f"{launch.name} declares no argument {unknown}" if unknown else None)
    if head == "rviz2":
        share = "install/tdsg_ros/share/tdsg_ros/"
        path = words[words.index("-d") + 1]
        ok = path.startswith(share) and (REPO / path[len(share) :]).is_file()
        return "rviz2", None if ok else f"{path} is not a file the package installs"
    if head == "source":
        return "source", None if words[1:] == ["install/setup.bash"] else f"unexpected {cmd}"
    return head, f"unknown command {head!r}: add a check for it"


def test_readme_is_short_and_states_the_ci_test_command() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= 250, "README.md is for users: under 250 lines (details go in docs/)"
    assert "make test" in (REPO / ".ci" / "run").read_text()
    assert any(cmd == "make test" for _, cmd in shell_commands(text)), "README must give `make test`"
    assert "issue " not in text.lower(), "issue references belong in docs/, not the README"


def test_every_block_is_tagged() -> None:
    """Untagged blocks would escape the command check: shell is `sh`, pictures `text`."""
    infos = {info for info, _, _ in fenced_blocks(README.read_text())}
    assert infos <= {"sh", "text", "yaml"}, infos


def test_every_readme_command_is_accepted_and_exercised() -> None:
    text = README.read_text()
    found = [(n, c, False) for n, c in shell_commands(text)]
    found += [(n, c, True) for n, c in inline_commands(text)]
    assert len(found) > 30, found  # the extraction itself works
    problems, kinds = [], set()
    for line, cmd, inline in found:
        kind, why = check(cmd, inline)
        kinds.add(kind)
        if why:
            problems.append(f"README.md:{line}: `{cmd}`: {why}")
        if kind not in EXERCISED:
            problems.append(f"README.md:{line}: `{cmd}`: no entry for {kind!r} in EXERCISED")
    assert not problems, "\n".join(problems)
    for kind in kinds:
        path, marker = EXERCISED[kind]
        assert marker in (REPO / path).read_text(), f"{kind}: {path} no longer contains {marker!r}"


@pytest.mark.parametrize(
    "cmd, why",
    [
        ("tdsg bag convert data/a.bag data/a.npz", "required: --out"),  # the README once had this
        ("tdsg train --dataset d.npz --env pointmaze-large --preset huge --out r", "invalid choice"),
        ("tdsg ros launch --run r", "invalid choice"),
        ("make nosuch", "no Makefile target"),
        ("ros2 run tdsg_ros agent --ros-args -p nosuch:=1", "declares no parameter"),
        ("ros2 run tdsg_ros nosuch", "no executable"),
        ("ros2 launch tdsg_ros tdsg.launch.py nosuch:=1", "declares no argument"),
        ("torchrun --nproc-per-node 2 -m tdsg_ros.cli train --out r", "required"),
        ("rviz2 -d install/tdsg_ros/share/tdsg_ros/config/nosuch.rviz", "not a file"),
    ],
)
def test_the_check_rejects_what_the_tree_does_not_accept(cmd: str, why: str) -> None:
    _, err = check(cmd)
    assert err and why in err, err


def test_inline_fragments_are_checked_for_their_flags() -> None:
    assert check("tdsg eval RUN --no-render", inline=True)[1] is None
    assert "no option" in check("tdsg eval RUN --no-such-flag", inline=True)[1]
    assert _node_parameters("agent") >= {"run", "env", "sync", "command_interface"}
    assert {"env", "mode", "map"} <= _node_parameters("sim_bridge")
