"""`tdsg bench CONFIG --backend ray`: every bench job a Ray task, on this machine or a Ray cluster.

Each task runs `runner.run_job`, the very function the local backend runs in a thread: the same
subprocesses, the same run directories, evaluations and state.json. So a table made on Ray equals
one made locally, and either backend resumes what the other left. Ray adds placement and retries:

- a job asks Ray for `threads` CPUs and `gpus_per_job` GPUs (config fields), so a cluster runs as
  many jobs side by side as it has room for;
- a job whose worker dies (a node lost, a process killed) is started again up to `retries` times;
  its training resumes from the run directory's last checkpoint and finished evaluations are kept
  (`tdsg_learning.util.process` makes the trainer die with the worker, so no orphan writes on);
- an exception inside a job is the job's failure, reported like the local backend's, not retried.

On a multi-machine cluster every node needs tdsg_ros installed and the config's paths (datasets,
`results_root`, `runs_root`, relative to the directory `tdsg bench` runs in) on a filesystem every
node mounts at the same place: tasks change into the driver's working directory first, and
state.json updates take a file lock there. Ray is optional: `pip install '.[cluster]'`.

Without `--address` the private Ray instance listens on 127.0.0.1 only (`init_settings`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from tdsg_learning.experiments.config import BenchConfig, Job
from tdsg_learning.experiments.state import Paths

WORKER_NICENESS = "RAY_worker_niceness"  # read by the raylet at ray.init (ray_constants)
# Ray's switch for clusters on macOS/Windows: off, a node takes the loopback address as its own, and
# the GCS, raylet, object manager and workers then listen on 127.0.0.1 only. On Linux it is on by
# default, and a private instance listened on all interfaces (five ports, measured with Ray 2.60).
SINGLE_HOST = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
LOOPBACK = "127.0.0.1"

# What the driver does when a job ends: (job, its result or None, the error text or None).
OnDone = Callable[[Job, dict[str, Any] | None, str | None], None]


def require_ray() -> Any:
    """The `ray` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            "--backend ray needs Ray, an optional dependency: pip install '.[cluster]' "
            "(or pip install -r requirements-cluster.txt)"
        ) from e
    return ray


def init_settings(address: str | None, num_cpus: int) -> tuple[dict[str, Any], dict[str, str]]:
    """(ray.init keyword arguments, environment variables to set first) for `run_jobs`.

    `address` None: a private instance of `num_cpus` CPUs bound to the loopback interface (nothing
    on this machine's network may reach it: token auth alone guarded it). Otherwise join that
    cluster, whose nodes must reach each other: its own settings decide what it listens on."""
    # Ray runs its workers at nice 15 unless told otherwise; a bench job is the work itself, and on
    # a machine with other load a niced job starves (the local backend's jobs run at nice 0).
    env = {WORKER_NICENESS: os.environ.get(WORKER_NICENESS, "0")}
    init: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address is None:
        init["num_cpus"] = num_cpus
        env[SINGLE_HOST] = "0"
    else:
        init["address"] = address
    return init, env


def start(ray: Any, address: str | None, num_cpus: int) -> None:
    """`ray.init` with `init_settings`; a private instance that did not bind to loopback is stopped.

    Ray reads SINGLE_HOST when `ray._private.ray_constants` is imported, so when ray was imported
    before the variable was set the module's constant is set too."""
    init, env = init_settings(address, num_cpus)
    os.environ.update(env)
    if address is None:
        consts = getattr(getattr(ray, "_private", None), "ray_constants", None)
        if consts is not None and hasattr(consts, "ENABLE_RAY_CLUSTER"):
            consts.ENABLE_RAY_CLUSTER = False
    ray.init(**init)
    if address is None:
        node_ip = ray.util.get_node_ip_address()
        if node_ip != LOOPBACK:
            ray.shutdown()
            raise RuntimeError(
                f"--backend ray: the private Ray instance took address {node_ip}, not {LOOPBACK} "
                f"({SINGLE_HOST}=0 had no effect in this Ray version); pass --address to use a cluster"
            )


# One job, as `runner.run_job` does it (passed in: this module is the runner's, not the reverse).
RunJob = Callable[[BenchConfig, Paths, Job], dict[str, Any]]


def _run_job_in(cwd: str, run_job: RunJob, cfg: BenchConfig, paths: Paths, job: Job) -> dict[str, Any]:
    """The task body: the local backend's `run_job`, from the driver's working directory."""
    os.chdir(cwd)  # the config's relative paths mean what they mean to the driver
    return run_job(cfg, paths, job)


def run_jobs(
    run_job: RunJob,
    cfg: BenchConfig,
    paths: Paths,
    jobs: list[Job],
    on_done: OnDone,
    address: str | None,
    n_par: int,
) -> None:
    """Run `run_job` for each of `jobs` as a Ray task and call `on_done` for each as it finishes.

    `address`: None starts a private Ray instance on this machine with room for `n_par` jobs;
    "auto" or "HOST:PORT" joins a running cluster. A Ray instance that is already initialised
    (e.g. a test's `ray.init(num_cpus=2)`) is used as it is and left running."""
    ray = require_ray()
    started_here = not ray.is_initialized()
    if started_here:
        start(ray, address, max(1, n_par * cfg.threads))
    try:
        task = ray.remote(_run_job_in).options(
            num_cpus=cfg.threads,
            num_gpus=cfg.gpus_per_job,
            max_retries=cfg.retries,  # worker deaths only: a job's own exception is its result
            retry_exceptions=False,
        )
        cwd = os.getcwd()
        refs = {task.remote(cwd, run_job, cfg, paths, job): job for job in jobs}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            job = refs[done[0]]
            try:
                result = ray.get(done[0])
            except ray.exceptions.RayTaskError as e:  # run_job raised: the cause is the message
                cause = getattr(e, "cause", None)
                on_done(job, None, str(cause) if cause is not None else str(e))
            except ray.exceptions.RayError as e:  # the worker died more than `retries` times
                on_done(job, None, f"Ray gave up on the job after {cfg.retries} retries: {e}")
            else:
                on_done(job, result, None)
    finally:
        if started_here:
            ray.shutdown()
