"""A bench config (YAML, see configs/bench/): its schema, checks naming the file and field, its jobs."""

from __future__ import annotations

import os
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tdsg_learning.experiments import config_schema as schema


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of the bench."""

    name: str  # row label, e.g. pointmaze-large-stitch
    env: str  # evaluation env, e.g. pointmaze-large
    path: str  # dataset file (relative paths are relative to the working directory)
    collect: tuple[str, ...] = ()  # `tdsg collect` arguments used when `path` does not exist
    methods: tuple[str, ...] = ()  # method labels to run on it (empty: all)
    overrides: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()  # per base method: config overrides
    seeds: tuple[int, ...] = ()  # restrict every method row to these seeds here (empty: the rows' seeds)

    def overrides_for(self, method: str) -> dict[str, Any]:
        """Config overrides this dataset asks of `method` (e.g. OGBench's stitch goal mix)."""
        return dict(dict(self.overrides).get(method, ()))


BACKENDS = ("local", "ray")  # where `tdsg bench` runs jobs: its own subprocesses, or Ray tasks


@dataclass(frozen=True)
class MethodSpec:
    """One row of the table: a method with its config overrides."""

    label: str  # row label, unique in the config (e.g. tdsg-d15)
    method: str  # `tdsg train --method`
    seeds: tuple[int, ...]  # training seeds
    overrides: tuple[tuple[str, Any], ...] = ()  # `--set key=value` for tdsg train
    minutes: float | None = None  # this row's time budget (None: the config's `minutes`)


@dataclass(frozen=True)
class EvalSpec:
    """Evaluation protocol of the bench."""

    evaluations: int = (
        3  # snapshots evaluated per run: the final one and every `snapshot_every` steps before it
    )
    table_last: int = 3  # the table averages the last this-many evaluations of each run
    snapshot_every: int = 0  # training steps between snapshots (0: the preset's checkpoint_every)
    snapshot_span: float = 0.0  # > 0 (needs compute): the evaluations spread over this last fraction of
    # the last gradient stage, e.g. 0.2 with 5 evaluations: at 80, 85, 90, 95, 100% (experiments.protocol)
    suite_episodes: int = 10  # episodes per suite task
    random_pairs: int = 50  # held-out random (start, goal) pairs ≥ 6 BFS cells apart, one episode each
    far_pairs: int = 0  # far random pairs (≥ 15 BFS cells apart), one episode each; 0: no far set
    workers: int = 1  # eval worker processes per job (jobs already run side by side)
    seed: int = 0  # seed of the random pairs and of the reset noise
    render: bool = True  # GIFs + Figure-4 plot for the final checkpoint's suite evaluation


@dataclass(frozen=True)
class ComputeSpec:
    """Equal work for every job: `minutes` of the calibration machine, as fixed step counts (rates.py)."""

    minutes: float  # per job, every method alike (a row's `minutes` replaces it for that row)
    rates: str  # rates file (tdsg bench --calibrate); relative paths are relative to the working directory


@dataclass
class BenchConfig:
    """A parsed bench YAML."""

    name: str  # results/<name>/
    preset: str  # `tdsg train --preset`
    datasets: list[DatasetSpec]
    methods: list[MethodSpec]
    eval: EvalSpec
    parallel: int | str = "auto"  # jobs side by side; "auto" = one single-threaded job per core
    threads: int = 1  # torch/OMP threads per job
    train_args: tuple[str, ...] = ()  # extra `tdsg train` arguments for every job
    minutes: float | None = None  # time budget per job, every method alike (None: the preset's)
    clock: str = "cpu"  # what `minutes` counts: each job's process CPU time, or "wall" time
    description: str = ""  # one paragraph shown at the top of table.md
    results_root: str = "results"  # parent of results/<name>/
    runs_root: str = ""  # where run directories go; default results/<name>/runs
    source: str = ""  # path of the YAML file
    gpus_per_job: float = 0.0  # --backend ray: GPUs each job asks Ray for (train_args picks --device)
    retries: int = 3  # --backend ray: how often a job whose worker died is started again (resuming)
    compute: ComputeSpec | None = None  # calibrated step budgets instead of a time budget (`minutes`)


@dataclass(frozen=True)
class Job:
    """One training run and its evaluations."""

    dataset: DatasetSpec
    method: MethodSpec
    seed: int

    @property
    def job_id(self) -> str:
        return f"{self.dataset.name}/{self.method.label}/seed{self.seed}"


def _require(d: dict, key: str, where: str) -> Any:
    if key not in d:
        raise ValueError(f"{where}: missing required field '{key}'")
    return d[key]


def load_config(path: str | Path) -> BenchConfig:
    """Parse and check a bench YAML; errors name the file and the field."""
    path = Path(path)
    raw = _read_yaml(path)
    where = str(path)
    # Every field of BenchConfig (whatever it has now) is a key, and `seeds`, the rows' default.
    schema.check_keys(raw, (set(BenchConfig.__dataclass_fields__) - {"source"}) | {"seeds"}, where)
    seeds_default = tuple(int(s) for s in schema.items(raw.get("seeds", [0]), f"{where}: seeds"))
    schema.check_unique(seeds_default, "seeds", f"{where}: seeds")
    methods = _methods(_require(raw, "methods", where), seeds_default, where)
    datasets = _datasets(_require(raw, "datasets", where), [m.label for m in methods], where)
    ev = raw.get("eval", {}) or {}
    known = set(EvalSpec.__dataclass_fields__)
    bad = set(ev) - known
    if bad:
        raise ValueError(f"{where}: eval: unknown fields {sorted(bad)} (known: {sorted(known)})")
    parallel = raw.get("parallel", "auto")
    if parallel != "auto" and (not isinstance(parallel, int) or parallel < 1):
        raise ValueError(f"{where}: parallel must be 'auto' or a positive integer, got {parallel!r}")
    train_args = raw.get("train_args", [])
    if isinstance(train_args, str):
        train_args = shlex.split(train_args)
    clock = raw.get("clock", "cpu")
    if clock not in ("cpu", "wall"):
        raise ValueError(f"{where}: clock must be 'cpu' or 'wall', got {clock!r}")
    compute = _compute(raw.get("compute"), where)
    if compute is not None and raw.get("minutes") is not None:
        raise ValueError(f"{where}: give 'compute' (step budgets) or 'minutes' (a time budget), not both")
    return BenchConfig(
        compute=compute,
        name=schema.check_component(str(raw.get("name", path.stem)), "name", where),  # results/<name>/
        preset=str(raw.get("preset", "cpu")),
        datasets=datasets,
        methods=methods,
        eval=EvalSpec(**ev),
        parallel=parallel,
        threads=int(raw.get("threads", 1)),
        train_args=tuple(str(x) for x in train_args),
        description=str(raw.get("description", "")).strip(),
        results_root=str(raw.get("results_root", "results")),
        runs_root=str(raw.get("runs_root", "")),
        minutes=_minutes(raw.get("minutes"), where),
        clock=clock,
        source=str(path),
        gpus_per_job=_non_negative(raw.get("gpus_per_job", 0.0), "gpus_per_job", where),
        retries=int(_non_negative(raw.get("retries", 3), "retries", where)),
    )


def _read_yaml(path: Path) -> dict[str, Any]:
    """The file's top-level mapping; one-line errors for a missing, unreadable or non-mapping file."""
    import yaml

    if not path.exists():
        raise FileNotFoundError(f"bench config {path} does not exist")
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: not a readable YAML file ({str(exc).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    return raw


def _methods(rows: Any, seeds_default: tuple[int, ...], where: str) -> list[MethodSpec]:
    """The `methods` rows (a bare name is a row with only `method`); labels unique and path-safe."""
    methods: list[MethodSpec] = []
    for i, m in enumerate(schema.items(rows, f"{where}: methods")):
        if isinstance(m, str):
            m = {"method": m}
        mw = f"{where}: methods[{i}]"
        schema.check_keys(schema.mapping(m, mw), MethodSpec.__dataclass_fields__, mw)
        method = str(_require(m, "method", mw))
        overrides = m.get("overrides") or {}
        if not isinstance(overrides, dict):
            raise ValueError(f"{mw}.overrides: expected a mapping key: value")
        methods.append(
            MethodSpec(
                label=str(m.get("label", method)),
                method=method,
                seeds=tuple(int(s) for s in m.get("seeds", seeds_default)),
                overrides=tuple(sorted(overrides.items())),
                minutes=_minutes(m.get("minutes"), mw),
            )
        )
    labels = [m.label for m in methods]
    dup = {x for x in labels if labels.count(x) > 1}
    if dup:
        raise ValueError(f"{where}: methods: duplicate labels {sorted(dup)} (give each row a 'label')")
    for i, m in enumerate(methods):
        schema.check_component(m.label, "label", f"{where}: methods[{i}]")  # runs/<dataset>/<label>/
        schema.check_unique(m.seeds, "seeds", f"{where}: methods[{i}].seeds")
    return methods


def _datasets(rows: Any, labels: list[str], where: str) -> list[DatasetSpec]:
    """The `datasets` rows, each naming only method labels of this config; names unique and path-safe."""
    datasets: list[DatasetSpec] = []
    for i, d in enumerate(schema.items(rows, f"{where}: datasets")):
        dw = f"{where}: datasets[{i}]"
        schema.check_keys(schema.mapping(d, dw), DatasetSpec.__dataclass_fields__, dw)
        only = tuple(str(x) for x in d.get("methods", []))
        unknown = set(only) - set(labels)
        if unknown:
            raise ValueError(f"{dw}.methods: {sorted(unknown)} are not method labels of this config {labels}")
        collect = d.get("collect", [])
        if isinstance(collect, str):
            collect = shlex.split(collect)
        d_over = d.get("overrides") or {}
        if not isinstance(d_over, dict) or not all(isinstance(v, dict) for v in d_over.values()):
            raise ValueError(f"{dw}.overrides: expected a mapping method: {{key: value}}")
        datasets.append(
            DatasetSpec(
                name=str(_require(d, "name", dw)),
                env=str(_require(d, "env", dw)),
                path=str(_require(d, "path", dw)),
                collect=tuple(str(x) for x in collect),
                methods=only,
                overrides=tuple(sorted((str(m), tuple(sorted(o.items()))) for m, o in d_over.items())),
                seeds=tuple(int(x) for x in d.get("seeds", [])),
            )
        )
    for i, ds in enumerate(datasets):
        schema.check_component(ds.name, "name", f"{where}: datasets[{i}]")  # runs/<dataset>/
        schema.check_unique(ds.seeds, "seeds", f"{where}: datasets[{i}].seeds")
    schema.check_unique([ds.name for ds in datasets], "dataset names", f"{where}: datasets")
    return datasets


def _non_negative(value: Any, name: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
        raise ValueError(f"{where}: {name} must be a number >= 0, got {value!r}")
    return float(value)


def _compute(value: Any, where: str) -> ComputeSpec | None:
    if value is None:
        return None
    if not isinstance(value, dict) or set(value) != {"minutes", "rates"}:
        raise ValueError(f"{where}: compute must be a mapping with exactly 'minutes' and 'rates'")
    minutes = _minutes(value["minutes"], f"{where}: compute")
    if not isinstance(value["rates"], str) or not value["rates"]:
        raise ValueError(f"{where}: compute.rates must name a rates file (tdsg bench --calibrate)")
    return ComputeSpec(float(minutes), value["rates"])  # type: ignore[arg-type]


def _minutes(value: Any, where: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < float("inf"):
        raise ValueError(f"{where}: minutes must be a finite number > 0, got {value!r}")
    return float(value)


def jobs_of(cfg: BenchConfig) -> list[Job]:
    """All (dataset, method row, seed) jobs, datasets outermost."""
    out = []
    for d in cfg.datasets:
        for m in cfg.methods:
            if d.methods and m.label not in d.methods:
                continue
            for s in m.seeds:
                if not d.seeds or s in d.seeds:
                    out.append(Job(d, m, s))
    return out


def parallel_jobs(cfg: BenchConfig, n_jobs: int) -> int:
    if cfg.parallel == "auto":
        return max(1, min(n_jobs, (os.cpu_count() or 1) // max(1, cfg.threads)))
    return max(1, min(n_jobs, int(cfg.parallel)))


def job_overrides(job: Job) -> dict[str, Any]:
    """Dataset-level overrides for the job's method, then the method row's own (which win)."""
    return {**job.dataset.overrides_for(job.method.method), **dict(job.method.overrides)}
