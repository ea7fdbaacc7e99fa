"""Run independent jobs (one per sequence) on a local process pool or as Ray tasks.

A job is a picklable function and its arguments; its result is gathered under its key. A job
that raises, or whose worker process dies, gives a :class:`JobFailure` in its place and the
others go on (locally, the jobs a dead worker cut off are run again one by one). Ray is
optional (``pip install evvo[ray]``): a local Ray instance by default, an existing cluster
with ``address`` (``ray://host:10001`` or ``auto``); ``cpus``/``gpus`` are the resources each
task asks for. Paths in a job's arguments are opened by the worker, so on a cluster they must
be absolute and on storage every node sees (the callers resolve them on the driver).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

from evvo.errors import ConfigError

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Job:
    fn: Callable[..., Any]
    args: tuple


@dataclass(frozen=True)
class JobFailure:
    """A job that raised or whose worker died: ``error`` is one line."""

    error: str


@dataclass(frozen=True)
class ExecutorConfig:
    """Where jobs run: ``backend`` local | ray, ``workers`` (local processes, or the CPUs of a
    local Ray instance), Ray ``address``, resources per task."""

    backend: str = "local"
    workers: int = 2
    address: str | None = None
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0
    # local workers start from a fresh server process: forking a process whose OpenMP (torch)
    # or gRPC (Ray) threads are running can deadlock the child; "fork" only for closures
    start_method: str = "forkserver"

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ConfigError(f"--backend '{self.backend}': choose local or ray")
        if self.address is not None and self.backend != "ray":
            raise ConfigError("--address is only used with --backend ray")
        if self.workers < 1:
            raise ConfigError(f"--workers {self.workers}: must be at least 1")


def run_jobs(jobs: dict[str, Job], config: ExecutorConfig) -> dict[str, Any]:
    """Run every job; returns ``{key: result or JobFailure}`` in the order of ``jobs``."""
    if not jobs:
        return {}
    if config.backend == "ray":
        return _run_ray(jobs, config)
    return _run_local(jobs, config.workers, config.start_method)


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[-1] if text else ''}".rstrip(": ")


def _limit_threads(threads: int) -> None:
    """Worker initialiser: share the machine's cores among the workers (torch and OpenMP would
    each start one thread per core, and N workers x N threads on N cores thrash: 6x slower
    in ``evvo bench --batch``). Ray does the same for its tasks (``OMP_NUM_THREADS``)."""
    import os

    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:
        pass
    import cv2

    cv2.setNumThreads(threads)


def _run_local(jobs: dict[str, Job], workers: int, start_method: str) -> dict[str, Any]:
    """A pool of ``workers``; a job whose process dies breaks the pool for every job still
    running, so those are run again one per fresh pool: only the one that kills its worker
    fails."""
    results, unfinished = _pool_round(jobs, workers, start_method)
    for key in unfinished:
        alone, died = _pool_round({key: jobs[key]}, 1, start_method)
        results.update(alone)
        if died:
            results[key] = JobFailure("worker failed: its process died (killed or crashed)")
    return {key: results[key] for key in jobs}


def _pool_round(
    jobs: dict[str, Job], workers: int, start_method: str
) -> tuple[dict[str, Any], list[str]]:
    """Results of the jobs that finished or raised, and the keys cut off by a dead worker."""
    import multiprocessing
    import os
    from concurrent.futures.process import BrokenProcessPool

    results: dict[str, Any] = {}
    unfinished: list[str] = []
    workers = max(1, min(workers, len(jobs)))
    threads = max(1, (os.cpu_count() or 1) // workers)
    # a forked child inherits the parent's thread pools: touching them may hang, so only fresh
    # workers get their share of the cores
    init = (None, ()) if start_method == "fork" else (_limit_threads, (threads,))
    context = multiprocessing.get_context(start_method)
    with ProcessPoolExecutor(workers, context, initializer=init[0], initargs=init[1]) as pool:
        futures = {key: pool.submit(job.fn, *job.args) for key, job in jobs.items()}
        for key, future in futures.items():
            try:
                results[key] = future.result()
            except BrokenProcessPool:
                unfinished.append(key)
            except Exception as err:  # the job raised
                results[key] = JobFailure(f"worker failed: {_one_line(err)}")
    return results, unfinished


def import_ray():
    """The ``ray`` module, or a one-line error telling how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "--backend ray needs Ray: pip install 'evvo[ray]' (or pip install ray)"
        ) from None
    return ray


def init_ray(config: ExecutorConfig):
    """Connect to ``config.address`` or start a local instance with ``config.workers`` CPUs."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if config.address is None:
        kwargs.update(num_cpus=config.workers, num_gpus=0 if config.gpus_per_task == 0 else None)
    try:
        ray.init(address=config.address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as err:
        where = config.address or "a local instance"
        raise ConfigError(f"cannot start Ray on {where}: {_one_line(err)}") from None
    return ray


def _run_ray(jobs: dict[str, Job], config: ExecutorConfig) -> dict[str, Any]:
    ray = init_ray(config)
    options = {"num_cpus": config.cpus_per_task, "num_gpus": config.gpus_per_task}
    remote = {}
    refs = {}
    for key, job in jobs.items():
        if job.fn not in remote:
            remote[job.fn] = ray.remote(max_retries=0, **options)(job.fn)
        refs[key] = remote[job.fn].remote(*job.args)
    results: dict[str, Any] = {}
    for key, ref in refs.items():
        try:
            results[key] = ray.get(ref)
        except Exception as err:  # RayTaskError (the job raised), WorkerCrashedError, ...
            cause = getattr(err, "cause", None)
            results[key] = JobFailure(f"ray task failed: {_one_line(cause or err)}")
    return results
