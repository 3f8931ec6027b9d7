"""What reports say about the machine (issue 33): the CPU's bf16 units, the matmul path torch really
takes, and the numerics record a run keeps in stages.json."""

from __future__ import annotations

import json
from types import SimpleNamespace

import torch

from tdsg_learning.util import hardware


def test_the_probe_agrees_with_the_cpu_and_leaves_the_precision_as_it_was():
    before = torch.get_float32_matmul_precision()
    active = hardware.bf16_matmul_active("cpu")
    assert torch.get_float32_matmul_precision() == before
    if not hardware.cpu_bf16_units():  # no bf16 units: torch has nothing to round with
        assert active is False
    hw = hardware.hardware()
    assert hw["bf16_matmul"] == active and hw["cpu_bf16"] == hardware.cpu_bf16_units()


def test_numerics_say_which_path_and_whether_bf16_was_in_effect():
    active = hardware.bf16_matmul_active("cpu")
    fast = hardware.numerics(SimpleNamespace(fast=True, bf16_matmul=True))
    assert fast["path"] == "compiled" and fast["bf16_matmul_requested"] and fast["bf16_matmul"] == active
    assert fast["torch"] == torch.__version__ and fast["cpu"] == hardware.hardware()["cpu"]
    eager = hardware.numerics(SimpleNamespace(fast=False, bf16_matmul=True))
    assert eager["path"] == "eager" and eager["bf16_matmul"] is False
    assert "only the compiled path" in eager["bf16_matmul_why"]
    off = hardware.numerics(SimpleNamespace(fast=True, bf16_matmul=False, compile=False))
    assert off["bf16_matmul"] is False and "not requested" in off["bf16_matmul_why"]
    ref = hardware.numerics(SimpleNamespace(compile=True))  # TDSG's reference path with compiled losses
    assert ref["path"] == "eager (losses compiled)"
    line = hardware.describe(fast)
    assert fast["cpu"] in line and f"torch {torch.__version__}" in line and "compiled update" in line
    assert ("bf16 matmuls on" if active else "bf16 matmuls off") in line
    assert "not recorded" in hardware.describe(None)


def test_run_numerics_reads_stages_json(tmp_path):
    assert hardware.run_numerics(tmp_path) is None  # no stages.json
    (tmp_path / "stages.json").write_text(json.dumps({"psi": {"kind": "gradient"}}))
    assert hardware.run_numerics(tmp_path) is None  # a run from before the record
    record = hardware.numerics(SimpleNamespace(fast=False))
    (tmp_path / "stages.json").write_text(json.dumps({"psi": {}, "numerics": record}))
    assert hardware.run_numerics(tmp_path) == record
