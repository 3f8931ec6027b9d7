"""metrics.csv (long format) and TensorBoard for a training run, truncated to the checkpoint on resume."""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable
from pathlib import Path

import torch

from tdsg_learning.training import rundir
from tdsg_learning.training.updates import Info


class Metrics:
    """metrics.csv (long format) + TensorBoard, truncated to the checkpoint on resume."""

    FIELDS = ["stage", "step", "global_step", "name", "value", "wall_s"]

    def __init__(self, run_dir: Path, global_step: int, keep: Callable[[dict], bool] | None, tb: bool):
        self.path = run_dir / rundir.METRICS
        if keep is not None and self.path.exists():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if keep(r)]
            buf = io.StringIO()
            w = csv.DictWriter(buf, self.FIELDS)
            w.writeheader()
            w.writerows(rows)
            rundir.atomic_write_bytes(self.path, buf.getvalue().encode())
        elif keep is None or not self.path.exists():
            rundir.atomic_write_bytes(self.path, (",".join(self.FIELDS) + "\n").encode())
        self.file = open(self.path, "a", newline="")  # noqa: SIM115 - closed in close()
        self.writer = csv.writer(self.file)
        self.tb = None
        if tb:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / rundir.TB), purge_step=global_step if keep else None)
        self.t0 = time.perf_counter()

    def log(self, stage: str, step: int, global_step: int, values: dict[str, float]) -> None:
        wall = round(time.perf_counter() - self.t0, 3)
        for k, v in values.items():
            self.writer.writerow([stage, step, global_step, k, f"{v:.6g}", wall])
            if self.tb is not None:
                self.tb.add_scalar(f"{stage}/{k}", v, global_step)
        self.file.flush()

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def to_floats(info: Info) -> dict[str, float]:
    keys = list(info)
    vals = [v if isinstance(v, torch.Tensor) else torch.tensor(float(v)) for v in info.values()]
    if not vals:
        return {}
    flat = torch.stack([v.detach().float().reshape(()) for v in vals]).cpu().tolist()
    return dict(zip(keys, flat, strict=True))


class NullMetrics:
    """What a data-parallel rank other than 0 logs to: nothing (rank 0 writes metrics.csv and tb/)."""

    def log(self, stage: str, step: int, global_step: int, values: dict[str, float]) -> None:
        pass

    def close(self) -> None:
        pass
