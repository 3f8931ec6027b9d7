"""Is a `tdsg demo` output the same as another's? (issue 26: a refactor leaves `make demo` unchanged.)

    .venv/bin/python benchmarks/demo_compare.py runs/demo OLD_TREE_DEMO_OUT

Run the demo twice with the same seed, once from each tree (`PYTHONPATH=OLD_TREE python -m
tdsg_ros.cli demo --out B`), then compare the two output folders:
- the dataset and the anchors: every array (metadata is printed where it differs, not judged:
  paths and new fields change with the tree);
- the trained weights, byte for byte;
- offline evaluation (`run/eval.json`) and the closed loop (`closed_loop.json`): each episode's
  success and step count, and the largest difference of its final distance to the goal.
Exit 0 when every array, the weights and every episode's success and steps are equal.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _arrays(a: Path, b: Path) -> tuple[bool, list[str]]:
    za, zb = np.load(a), np.load(b)
    same, notes = True, []
    for key in sorted(set(za.files) | set(zb.files)):
        if key not in za.files or key not in zb.files:
            same = False
            notes.append(f"{a.name}: {key} only in {'the first' if key in za.files else 'the second'}")
        elif key.endswith("json"):
            if str(za[key]) != str(zb[key]):
                ja, jb = json.loads(str(za[key])), json.loads(str(zb[key]))
                keys = sorted(k for k in set(ja) | set(jb) if ja.get(k) != jb.get(k))
                notes.append(f"{a.name}: {key} differs in {', '.join(keys)} (not judged)")
        elif not np.array_equal(za[key], zb[key]):
            same = False
            notes.append(f"{a.name}: {key} differs")
    return same, notes


def _episodes(a: Path, b: Path, key: str) -> tuple[bool, str]:
    ea, eb = json.loads(a.read_text())[key], json.loads(b.read_text())[key]
    if len(ea) != len(eb):
        return False, f"{a.name}: {len(ea)} against {len(eb)} episodes"
    outcome = [(x["success"], x["steps"]) == (y["success"], y["steps"]) for x, y in zip(ea, eb, strict=True)]
    wins = (sum(x["success"] for x in ea), sum(y["success"] for y in eb))
    gaps = [abs(x["final_distance"] - y["final_distance"]) for x, y in zip(ea, eb, strict=True)
            if "final_distance" in x and "final_distance" in y]  # fmt: skip
    gap = f", final distance within {max(gaps):.2g} m" if gaps else ""
    equal = f"{sum(outcome)}/{len(ea)} episodes with equal success and steps"
    return all(outcome), f"{a.name}: {equal} ({wins[0]} / {wins[1]} successes){gap}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("first", type=Path, help="a demo output folder (tdsg demo --out)")
    ap.add_argument("second", type=Path, help="the other one")
    a = ap.parse_args()
    checks: list[tuple[bool, str]] = []
    for rel in ("dataset.npz", "run/anchors.npz"):
        same, notes = _arrays(a.first / rel, a.second / rel)
        checks.append((same, f"{rel}: every array {'equal' if same else 'NOT equal'}"))
        checks += [(True, "  " + n) for n in notes]
    weights = "run/weights.safetensors"
    same = (a.first / weights).read_bytes() == (a.second / weights).read_bytes()
    checks.append((same, f"{weights}: {'byte-identical' if same else 'DIFFERENT'}"))
    checks.append(_episodes(a.first / "run/eval.json", a.second / "run/eval.json", "episodes_detail"))
    checks.append(_episodes(a.first / "closed_loop.json", a.second / "closed_loop.json", "episodes"))
    for _, line in checks:
        print(line)
    ok = all(s for s, _ in checks)
    print(f"demo outputs {'unchanged' if ok else 'CHANGED'}: {a.first} against {a.second}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
