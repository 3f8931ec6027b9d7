"""The machine a result was measured on: CPU model, cores, Python, torch, load average, and the
numeric path training took on it (`numerics`: compiled or eager, bf16 matmuls on or off).

Results depend on all of these: the same demo gave 44/50 offline successes on an AMD EPYC without
bf16 units and 48/50 on a CPU with them (issue 33), so every report names them.
"""

from __future__ import annotations

import functools
import json
import os
import platform
from pathlib import Path
from typing import Any

# /proc/cpuinfo flags of units that compute float32 matrix products with bf16 inputs in hardware
# (x86: AVX512-BF16, AMX; Arm: the BF16 extension). Without them torch keeps float32 matmuls.
BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")


def _cpuinfo() -> tuple[str, set[str]]:
    """(model name, flags) of the first CPU in /proc/cpuinfo; ("", set()) where there is none."""
    model, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and not model:
                model = value.strip()
            elif key in ("flags", "Features") and not flags:  # x86, Arm
                flags = set(value.split())
    except OSError:
        pass
    return model, flags


def cpu_bf16_units() -> list[str]:
    """The bf16 matrix units this CPU reports (BF16_FLAGS present in its flags; [] for none)."""
    return [f for f in BF16_FLAGS if f in _cpuinfo()[1]]


@functools.lru_cache(maxsize=4)
def bf16_matmul_active(device: str = "cpu") -> bool:
    """Measured: does a float32 matmul under torch.set_float32_matmul_precision("medium") (what the
    fast path sets for `bf16_matmul`) round its inputs here?

    The flags say what the CPU has; this says what torch does with it (oneDNN picks the kernel).
    A 256×256 product is compared with float64: float32 is off by ~1e-6 relative, bf16 inputs
    (8 significant bits) by ~1e-3. The compiled step calls the same ATen matmul (inductor leaves
    matrix products to it on CPU), so the eager probe stands for it."""
    import torch

    gen = torch.Generator().manual_seed(0)
    a = torch.randn(256, 256, generator=gen).to(device)
    b = torch.randn(256, 256, generator=gen).to(device)
    exact = a.double() @ b.double()
    before = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("medium")
    try:
        approx = (a @ b).double()
    finally:
        torch.set_float32_matmul_precision(before)
    return bool(((approx - exact).abs().max() / exact.abs().max()).item() > 1e-4)


def hardware() -> dict[str, Any]:
    cpu, _ = _cpuinfo()
    info: dict[str, Any] = {
        "cpu": cpu or platform.processor() or "",
        "cores": os.cpu_count(),
        "cpu_bf16": cpu_bf16_units(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["cuda"] = torch.cuda.is_available()
        info["bf16_matmul"] = bf16_matmul_active("cpu")  # what bf16_matmul=True does on this CPU
    except ImportError:
        pass
    try:
        info["load_avg"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def numerics(config: Any, device: str = "cpu") -> dict[str, Any]:
    """The numeric path a training run took, for its stages.json: CPU, torch, compiled or eager,
    bf16 matmuls requested and in effect.

    `config` is the agent config (`fast`, `bf16_matmul`, TDSG's `compile`); fields it lacks count
    as off. bf16 is in effect only on the fast path (the only one that sets the matmul precision)
    and only where torch really rounds (`bf16_matmul_active`). A resumed run records the machine
    that finished it."""
    import torch

    fast = bool(getattr(config, "fast", False))
    requested = bool(getattr(config, "bf16_matmul", False))
    active = requested and fast and bf16_matmul_active(str(torch.device(device)))
    if fast:
        path = "compiled"
    elif getattr(config, "compile", False):
        path = "eager (losses compiled)"
    else:
        path = "eager"
    on_cpu = torch.device(device).type == "cpu"
    if active:
        why = "bf16 inputs, float32 accumulation" if on_cpu else "reduced precision on this device"
    elif not requested:
        why = "not requested, bf16_matmul=false"
    elif not fast:
        why = "requested, but only the compiled path uses bf16"
    elif on_cpu and not cpu_bf16_units():
        why = "requested, but this CPU has no bf16 units, so torch keeps float32"
    else:
        why = "requested, but torch keeps float32 on this device"
    cpu, _ = _cpuinfo()
    return {
        "cpu": cpu or platform.processor() or "",
        "cores": os.cpu_count(),
        "cpu_bf16": cpu_bf16_units(),
        "torch": torch.__version__,
        "device": str(device),
        "path": path,
        "bf16_matmul_requested": requested,
        "bf16_matmul": active,
        "bf16_matmul_why": why,
    }


def describe(record: dict[str, Any] | None) -> str:
    """One line for reports and tables from a `numerics` record (None: a run from before they were
    recorded)."""
    if not record:
        return "not recorded (no run directory, or a run from before stages.json recorded them)"
    units = ", ".join(record.get("cpu_bf16") or []) or "none"
    bf16 = "on" if record.get("bf16_matmul") else "off"
    device = record.get("device", "cpu")
    where = "" if device == "cpu" else f" on {device}"
    return (
        f"CPU {record.get('cpu') or '?'} ({record.get('cores', '?')} cores, bf16 units: {units}), "
        f"torch {record.get('torch', '?')}, {record.get('path', '?')} update{where}, "
        f"bf16 matmuls {bf16}: {record.get('bf16_matmul_why', '?')}"
    )


def run_numerics(run_dir: str | Path) -> dict[str, Any] | None:
    """The `numerics` record of a run directory's stages.json; None where there is none."""
    try:
        record = json.loads((Path(run_dir) / "stages.json").read_text()).get("numerics")
    except (OSError, ValueError, AttributeError):
        return None
    return record if isinstance(record, dict) else None


def numerics_lines(numerics: dict[str, str]) -> list[str]:
    """Bench-table lines for the jobs' numeric paths ({job id: `describe` of its run's record}): one
    line when all agree, else which jobs took which (bf16 matmuls and compiled or eager updates
    move results, so methods compare only within one)."""
    kinds = sorted(set(numerics.values()))
    if len(kinds) == 1:
        return [f"- numerics: {kinds[0]} ({len(numerics)} job(s))"]
    lines = ["- numerics differ between jobs (compare methods whose jobs share them):"] if kinds else []
    for kind in kinds:
        jobs = sorted(j for j, k in numerics.items() if k == kind)
        lines.append(f"  - {kind}: {len(jobs)} job(s): " + ", ".join(f"`{j}`" for j in jobs))
    return lines
