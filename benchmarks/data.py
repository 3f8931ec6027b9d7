"""Data pipeline benchmark: collection steps/s (with bag writing), conversion msg/s, peak memory.

    .venv/bin/python benchmarks/data.py                  # the navigate recipe: 1000 x 1001 steps
    .venv/bin/python benchmarks/data.py --steps 100000   # quicker
    .venv/bin/python benchmarks/data.py --env antmaze-medium --steps 20000 [--expert experts/ant]
    .venv/bin/python benchmarks/data.py --steps 200000 --crc-compare 3
        # chunk CRCs off/on, alternating in one run: collection steps/s and conversion msg/s of each

Each phase runs in its own process (`tdsg collect`, then `tdsg bag convert`)
so its peak RSS is its own. Targets (issue 3): >= 4,000 steps/s, >= 150,000
msg/s, <= 1 GiB peak for a 1M-step bag; the ant (issue 15, expert + bag writing on one
core): >= 500 steps/s. Figures on a shared machine are noisy:
the load average is printed next to them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_CHILD = r"""
import json, resource, sys, time
phase, args = sys.argv[1], json.loads(sys.argv[2])
if args.get("no_crc"):  # the writer as before issue 13: rosbags' chunks with CRC 0
    import tdsg_ros.bag.mcap_crc as crc
    crc.install = lambda storage: False
t0, c0 = time.perf_counter(), time.process_time()
if phase == "collect":
    from tdsg_ros.bag.collect import CollectConfig, collect
    res = collect(CollectConfig(env=args["env"], kind=args["kind"], steps=args["steps"], seed=0,
                                expert=args.get("expert")), args["bag"], progress=True)
    out = {"steps": res.steps, "messages": res.messages, "seconds": res.seconds}
else:
    from tdsg_ros.bag.convert import convert
    rep = convert(args["bag"], args["out"], progress=True)
    out = {"rows": rep.rows, "messages": rep.messages_read, "seconds": rep.seconds}
out["wall"] = time.perf_counter() - t0
out["cpu_s"] = time.process_time() - c0  # this process's CPU time: steady under other users' load
out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print("RESULT " + json.dumps(out))
"""


def _phase(phase: str, args: dict) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, phase, json.dumps(args)], stdout=subprocess.PIPE, text=True, env=env
    )
    if proc.returncode != 0:
        raise SystemExit(f"benchmarks/data.py: the {phase} phase failed (exit {proc.returncode})")
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.2f}/{five:.2f} (1/5 min) on {os.cpu_count()} cores"


def _stand_in_expert(out: Path, env: str) -> str:
    """An expert of the default network size after 10 random steps (no updates): as fast as a trained one."""
    from tdsg_learning.expert.sac import SACConfig
    from tdsg_learning.expert.train import TrainConfig, train

    tc = TrainConfig(steps=10, start_steps=10, update_after=10**9, log_every=10, checkpoint_every=10)
    train(out, env, tc, SACConfig(), progress=False, tensorboard=False)
    return str(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=None, help="steps to collect (default: the recipe's, ~1M)")
    p.add_argument("--env", default="pointmaze-medium")
    p.add_argument("--kind", default="navigate", choices=["navigate", "stitch"])
    p.add_argument("--keep", default=None, help="keep the bag and dataset in this directory")
    p.add_argument("--expert", default=None,
                   help="antmaze: the expert that walks the ant (default: an untrained stand-in of the "
                   "default size; the rate does not depend on how well it walks)")  # fmt: skip
    p.add_argument(
        "--crc-compare", type=int, default=0, metavar="N",
        help="N rounds of collect + convert without and with chunk CRCs, alternating (issue 13)",
    )  # fmt: skip
    a = p.parse_args()
    if a.crc_compare:
        return _crc_compare(a)

    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="tdsg_bench_data_"))
    work.mkdir(parents=True, exist_ok=True)
    bag, out = work / "bag", work / "data.npz"
    if bag.exists():
        raise SystemExit(f"{bag} exists; pass an empty --keep directory")
    try:
        load_before = _load()
        t = time.time()
        legged = a.env.startswith("antmaze")
        expert = a.expert or (_stand_in_expert(work / "expert", a.env) if legged else None)
        col = _phase("collect", {"env": a.env, "kind": a.kind, "steps": a.steps, "bag": str(bag),
                                 "expert": expert})  # fmt: skip
        load_collect = _load()
        size = sum(f.stat().st_size for f in bag.iterdir())
        conv = _phase("convert", {"bag": str(bag), "out": str(out)})
        load_convert = _load()
        print(f"== data.py: {a.env} {a.kind}, {col['steps']} steps ({time.time() - t:.0f} s total)")
        print(f"machine: before {load_before}")
        print(
            f"collect: {col['steps'] / col['seconds']:,.0f} steps/s incl. bag writing "
            f"({col['steps']} steps, {col['messages']} messages, {col['seconds']:.1f} s, "
            f"bag {size / 2**20:.1f} MiB), peak RSS {col['peak_rss_mib']:.0f} MiB  [{load_collect}]"
        )
        print(
            f"convert: {conv['messages'] / conv['seconds']:,.0f} msg/s ({conv['messages']} messages -> "
            f"{conv['rows']} rows, {conv['seconds']:.1f} s), peak RSS {conv['peak_rss_mib']:.0f} MiB  "
            f"[{load_convert}]"
        )
        rate = ">= 500 steps/s (ant)" if expert else ">= 4,000 steps/s"
        print(f"targets: {rate}, >= 150,000 msg/s, <= 1024 MiB peak")
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(f"output: {'kept in ' + str(work) if a.keep else 'printed above (temporary files removed)'}")
    return 0


def _chunk_costs(mcap: Path) -> None:
    """In-process cost per chunk of the CRC next to what closing a chunk costs anyway (zstd)."""
    import zlib

    import zstandard
    from mcap.stream_reader import StreamReader
    from rosbags.rosbag2.storage_mcap import zstd  # the compressor rosbags closes chunks with

    with open(mcap, "rb") as f:
        chunk = next(r for r in StreamReader(f, emit_chunks=True).records if type(r).__name__ == "Chunk")
    raw = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    assert zlib.crc32(raw) == chunk.uncompressed_crc
    cost = {}
    for name, fn in (("crc32", lambda: zlib.crc32(raw)), ("zstd", lambda: zstd.compress(raw))):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 0.5:
            fn()
            n += 1
        cost[name] = (time.perf_counter() - t0) / n * 1e3
    print(
        f"per {len(raw) / 2**20:.2f} MiB chunk: zlib.crc32 {cost['crc32']:.2f} ms, "
        f"rosbags' zstd compress {cost['zstd']:.2f} ms (in process)"
    )


def _crc_compare(a: argparse.Namespace) -> int:
    """Chunk CRCs off (rosbags' CRC 0) and on, alternating, on one machine in one run."""
    import statistics

    work = Path(tempfile.mkdtemp(prefix="tdsg_bench_crc_"))
    keys = ("collect", "convert", "collect_cpu", "convert_cpu")
    rates: dict[str, dict[str, list[float]]] = {k: {q: [] for q in keys} for k in ("no CRC", "CRC")}
    print(f"== data.py --crc-compare {a.crc_compare}: {a.env} {a.kind}, {a.steps} steps per bag")
    print(f"machine: before {_load()}")
    try:
        for r in range(a.crc_compare):
            for label, no_crc in (("no CRC", True), ("CRC", False)):
                bag, out = work / f"bag{r}{int(no_crc)}", work / f"data{r}{int(no_crc)}.npz"
                spec = {"env": a.env, "kind": a.kind, "steps": a.steps, "bag": str(bag), "no_crc": no_crc}
                col = _phase("collect", spec)
                conv = _phase("convert", {"bag": str(bag), "out": str(out), "no_crc": no_crc})
                v = rates[label]
                v["collect"].append(col["steps"] / col["seconds"])
                v["convert"].append(conv["messages"] / conv["seconds"])
                v["collect_cpu"].append(col["steps"] / col["cpu_s"])
                v["convert_cpu"].append(conv["messages"] / conv["cpu_s"])
                print(
                    f"round {r + 1} {label:>6}: collect {v['collect'][-1]:,.0f} steps/s "
                    f"({v['collect_cpu'][-1]:,.0f} per CPU-s), convert {v['convert'][-1]:,.0f} msg/s "
                    f"({v['convert_cpu'][-1]:,.0f} per CPU-s)  [{_load()}]"
                )
                if r == 0 and not no_crc:
                    _chunk_costs(bag / f"{bag.name}.mcap")
                shutil.rmtree(bag)
                out.unlink()
        for label, v in rates.items():
            m = {k: statistics.median(x) for k, x in v.items()}
            print(
                f"median {label:>6}: collect {m['collect']:,.0f} steps/s "
                f"({m['collect_cpu']:,.0f} per CPU-s), "
                f"convert {m['convert']:,.0f} msg/s ({m['convert_cpu']:,.0f} per CPU-s)"
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
