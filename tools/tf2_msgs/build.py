"""Build and install the `tf2_msgs` interface (TFMessage) into a venv, from the ROS wheels' own tooling.

The Jazzy wheels on PyPI ship rclpy and common_interfaces but not `tf2_msgs`, whose
`tf2_msgs/msg/TFMessage` is what /tf and /tf_static carry (RViz, tf2 listeners). This
script does what `colcon build` of geometry2's tf2_msgs does, without CMake/ament_cmake
(not obtainable as wheels here): the rosidl generators of the venv (C, C typesupport,
Fast DDS C typesupport, introspection, Python) turn `TFMessage.msg` (geometry2's
definition, unchanged, so the type name and RIHS01 hash are the real ones) into sources,
gcc/g++ compile them against the wheels' headers and libraries, and the result is laid
out like the other ROS wheels: `lib/libtf2_msgs__*.so` (on the ROS bootstrapper's
LD_LIBRARY_PATH) and `lib/python3.X/site-packages/tf2_msgs/`.

    python tools/tf2_msgs/build.py [--prefix VENV] [--force]

Idempotent: a prefix whose tf2_msgs was built from the same definition and this script is
left alone (stamp file). Takes ~30-60 s on 2 cores.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PKG = "tf2_msgs"
MESSAGES = ["TFMessage"]  # geometry2's tf2_msgs/msg; the srv/action files are not needed here
TYPESUPPORTS = ("rosidl_typesupport_c", "rosidl_typesupport_fastrtps_c", "rosidl_typesupport_introspection_c")
DEPS = ["geometry_msgs", "std_msgs", "builtin_interfaces"]
RUNTIME = [
    "rosidl_runtime_c", "rosidl_typesupport_interface", "rcutils", "rosidl_typesupport_c",
    "rosidl_typesupport_fastrtps_c", "rosidl_typesupport_fastrtps_cpp", "rosidl_typesupport_introspection_c",
    "rosidl_dynamic_typesupport", "fastcdr", "rmw", "rosidl_runtime_cpp", "rcpputils",
]  # fmt: skip


def _stamp_text() -> str:
    h = hashlib.sha256(Path(__file__).read_bytes())
    for m in MESSAGES:
        h.update((HERE / f"{m}.msg").read_bytes())
    return h.hexdigest()


def _run(cmd: list[str], cwd: Path) -> None:
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"build_tf2_msgs: {' '.join(cmd[:3])} ... failed:\n{res.stderr[-4000:]}")


def _generate(work: Path, ros: Path) -> dict[str, Path]:
    """Run the rosidl generators (as their rosidl_cli extensions do) into work/<generator>."""
    os.environ.setdefault("AMENT_PREFIX_PATH", str(ros))
    from rosidl_adapter.msg import convert_msg_to_idl
    from rosidl_generator_c.cli import GenerateC
    from rosidl_generator_py.cli import GeneratePython
    from rosidl_typesupport_c.cli import GenerateCTypesupport
    from rosidl_typesupport_fastrtps_c.cli import GenerateFastRTPSCTypesupport
    from rosidl_typesupport_introspection_c.cli import GenerateIntrospectionCTypesupport

    idl_root = work / "idl"
    (work / "msg").mkdir(parents=True)
    for m in MESSAGES:
        shutil.copy(HERE / f"{m}.msg", work / "msg" / f"{m}.msg")
        convert_msg_to_idl(work, PKG, Path("msg") / f"{m}.msg", idl_root / "msg")
    files = [f"{idl_root}:msg/{m}.idl" for m in MESSAGES]
    include = [str(ros / "share")]
    out = {}
    for cls in (GenerateC, GenerateFastRTPSCTypesupport, GenerateIntrospectionCTypesupport,
                GenerateCTypesupport, GeneratePython):  # fmt: skip
        out[cls.__name__] = work / cls.__name__
        cls(cls.__name__).generate(PKG, files, include, out[cls.__name__])
    return out


def build(prefix: Path, force: bool = False) -> Path:
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    stamp = site / PKG / ".tdsg-build-stamp"
    if not force and stamp.is_file() and stamp.read_text() == _stamp_text():
        return site / PKG
    ros = Path(sys.prefix)  # the venv with the ROS wheels: headers, .msg/.idl files, libraries
    lib = prefix / "lib"
    lib.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="tf2_msgs-") as tmp:
        work = Path(tmp)
        gen = _generate(work, ros)
        inc = work / "include" / PKG / PKG / "msg"  # the wheels' layout: include/<pkg>/<pkg>/msg
        inc.mkdir(parents=True)
        for g in ("GenerateC", "GenerateFastRTPSCTypesupport", "GenerateIntrospectionCTypesupport"):
            shutil.copytree(gen[g] / "msg", inc, dirs_exist_ok=True)
        incs = [f"-I{work / 'include' / PKG}", f"-I{ros / 'include'}"]
        incs += [f"-I{ros / 'include' / d}" for d in DEPS + RUNTIME]
        py_inc = [f"-I{sysconfig.get_paths()['include']}"]
        try:
            import numpy

            py_inc.append(f"-I{numpy.get_include()}")
        except ImportError:
            pass
        flags = ["-shared", "-fPIC", "-O2", f"-L{ros / 'lib'}", f"-L{work}"]

        def so(name: str, sources: list[Path], libs: list[str], cxx: bool = False, extra: list[str] = ()):
            out = work / name
            compiler = "g++" if cxx else "gcc"
            std = ["-std=c++17"] if cxx else ["-std=c11"]
            _run([compiler, *std, *flags, *incs, *extra, "-o", str(out), *map(str, sources),
                  *[f"-l{x}" for x in libs]], work)  # fmt: skip
            return out

        dep = lambda suffix: [f"{d}__{suffix}" for d in DEPS]  # noqa: E731
        c_detail = gen["GenerateC"] / "msg" / "detail"
        built = [
            so(f"lib{PKG}__rosidl_generator_c.so", sorted(c_detail.glob("*.c")),
               [*dep("rosidl_generator_c"), "rosidl_runtime_c", "rcutils"]),
        ]  # fmt: skip
        built.append(so(
            f"lib{PKG}__rosidl_typesupport_fastrtps_c.so",
            sorted((gen["GenerateFastRTPSCTypesupport"] / "msg" / "detail").glob("*.cpp")),
            [f"{PKG}__rosidl_generator_c", *dep("rosidl_typesupport_fastrtps_c"), *dep("rosidl_generator_c"),
             "rosidl_typesupport_fastrtps_c", "rosidl_typesupport_fastrtps_cpp", "fastcdr", "rmw",
             "rosidl_runtime_c", "rcutils", "rosidl_dynamic_typesupport"],
            cxx=True))  # fmt: skip
        built.append(so(
            f"lib{PKG}__rosidl_typesupport_introspection_c.so",
            sorted((gen["GenerateIntrospectionCTypesupport"] / "msg" / "detail").glob("*.c")),
            [f"{PKG}__rosidl_generator_c", *dep("rosidl_typesupport_introspection_c"), "rosidl_runtime_c"],
            extra=[f"-L{work}"]))  # fmt: skip
        built.append(so(
            f"lib{PKG}__rosidl_typesupport_c.so",
            sorted((gen["GenerateCTypesupport"] / "msg").glob("*.cpp")),
            [f"{PKG}__rosidl_generator_c", *dep("rosidl_typesupport_c"), "rosidl_typesupport_c",
             "rosidl_runtime_c", "rcutils", "rcpputils"],
            cxx=True))  # fmt: skip
        py = gen["GeneratePython"]
        built.append(so(
            f"lib{PKG}__rosidl_generator_py.so", sorted((py / "msg").glob("*_s.c")),
            [f"{PKG}__rosidl_generator_c", f"{PKG}__rosidl_typesupport_c", *dep("rosidl_generator_py"),
             *dep("rosidl_generator_c"), "rosidl_runtime_c", "rcutils"],
            extra=py_inc))  # fmt: skip
        for lib_file in built:
            shutil.copy(lib_file, lib / lib_file.name)
        pkg_dir = site / PKG
        if pkg_dir.exists():
            shutil.rmtree(pkg_dir)
        (pkg_dir / "msg").mkdir(parents=True)
        (pkg_dir / "__init__.py").write_text("")
        for f in (py / "msg").glob("*.py"):
            shutil.copy(f, pkg_dir / "msg" / f.name)
        # One Python extension per typesupport (rclpy imports the rosidl_typesupport_c one).
        for ts in TYPESUPPORTS:
            ep = py / f"_{PKG}_s.ep.{ts}.c"
            ts_lib = f"{PKG}__{ts}"
            so(f"{PKG}_s__{ts}.so", [ep],
               [f"{PKG}__rosidl_generator_py", ts_lib, f"{PKG}__rosidl_generator_c", ts, "rosidl_runtime_c",
                "rcutils"], extra=py_inc)  # fmt: skip
            shutil.copy(work / f"{PKG}_s__{ts}.so", pkg_dir / f"{PKG}_s__{ts}.so")
        share = prefix / "share" / PKG / "msg"  # the definition, as ament packages install it
        share.mkdir(parents=True, exist_ok=True)
        for m in MESSAGES:
            shutil.copy(HERE / f"{m}.msg", share / f"{m}.msg")
        stamp.write_text(_stamp_text())
    return pkg_dir


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", default=sys.prefix, help="venv (prefix) to install into (this one)")
    parser.add_argument("--force", action="store_true", help="rebuild even when the stamp matches")
    args = parser.parse_args()
    path = build(Path(args.prefix).resolve(), args.force)
    print(f"tf2_msgs installed in {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
