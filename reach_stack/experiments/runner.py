"""Running a sweep's jobs: local worker processes by default, a Ray cluster on request.

Every backend runs the same `execute(job, root)` in the worker, which writes the job's
result.json, so the results folder looks the same whichever ran it. Finished jobs (a result of
this code version) are skipped before anything starts. A failing job is recorded as failed and
the others go on; the caller decides the exit code.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from reach_stack.errors import unknown
from reach_stack.experiments.errors import ExperimentError, JobInterruptedError, RayUnavailableError
from reach_stack.experiments.grid import JOBS_DIR, Job, is_finished, is_stale, job_dir, read_result, write_result

log = logging.getLogger(__name__)

JOB_LOG = "job.log"
RAY_HINT = "pip install ray, or run without --ray (local processes)"


@dataclass(frozen=True)
class RunnerConfig:
    """How to run jobs: `backend` a key of BACKENDS; `workers` parallel processes (local backend);
    `ray_address` a cluster address for `ray.init` (None: a local Ray instance)."""

    backend: str = "local"
    workers: int = 1
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ExperimentError(f"--jobs must be at least 1, got {self.workers}")


@dataclass(frozen=True)
class JobOutcome:
    """What became of one job: its result.json payload when it finished, else the error text."""

    name: str
    status: str  # "done", "skipped" (finished before) or "failed"
    wall_s: float = 0.0
    payload: dict[str, Any] | None = None
    error: str | None = None


def execute(job: Job, root: Path) -> JobOutcome:
    """Run one job in its folder and write its result.json; exceptions become a failed outcome."""
    run_dir = job_dir(root, job)
    run_dir.mkdir(parents=True, exist_ok=True)
    t0, cpu0 = time.perf_counter(), time.process_time()
    try:
        # trainings print their evaluations: into the job's log, so the CLI's stdout stays its own (--json)
        with (run_dir / JOB_LOG).open("a") as job_log, contextlib.redirect_stdout(job_log):
            result = job.task(job.params, run_dir, Path(root) / JOBS_DIR)
    except JobInterruptedError as exc:  # Ctrl-C / SIGTERM reached the training: stop the sweep, not just the job
        raise KeyboardInterrupt(str(exc)) from exc
    except Exception as exc:  # a job's failure must not take the sweep down: it is reported instead
        text = f"{type(exc).__name__}: {exc}"
        (run_dir / "error.txt").write_text(traceback.format_exc())
        return JobOutcome(job.name, "failed", time.perf_counter() - t0, error=text)
    wall_s = time.perf_counter() - t0
    # a process runs one job at a time (in a pool worker, or the sweep itself with --jobs 1): its CPU time is the job's
    write_result(run_dir, job, result, wall_s, cpu_s=time.process_time() - cpu0)
    return JobOutcome(job.name, "done", wall_s, payload=read_result(run_dir))


Backend = Callable[[Sequence[Job], Path, RunnerConfig, Callable[[JobOutcome], None]], list[JobOutcome]]


def _run_local(jobs: Sequence[Job], root: Path, cfg: RunnerConfig,
               on_done: Callable[[JobOutcome], None]) -> list[JobOutcome]:
    """In this process for one worker; else a pool of spawned processes (no forked torch/pybullet state)."""
    outcomes = []
    if cfg.workers == 1 or len(jobs) == 1:
        for job in jobs:
            outcomes.append(execute(job, root))
            on_done(outcomes[-1])
        return outcomes
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(cfg.workers, len(jobs)), mp_context=context) as pool:
        futures = {pool.submit(execute, job, root): job for job in jobs}
        for future in as_completed(futures):
            try:
                outcome = future.result()
            except Exception as exc:  # the worker process itself died (killed, out of memory)
                outcome = JobOutcome(futures[future].name, "failed", error=f"worker died: {exc}")
            outcomes.append(outcome)
            on_done(outcome)
    return outcomes


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(f"Ray is not installed: {RAY_HINT}") from None
    return ray


def _run_ray(jobs: Sequence[Job], root: Path, cfg: RunnerConfig,
             on_done: Callable[[JobOutcome], None]) -> list[JobOutcome]:
    """Each job a Ray task running `execute` (the results folder must be shared storage on a cluster)."""
    ray = _import_ray()
    try:
        ray.init(address=cfg.ray_address, ignore_reinit_error=True)
    except Exception as exc:  # ray raises ConnectionError, RuntimeError or its own types by version
        where = cfg.ray_address or "a local Ray instance"
        raise RayUnavailableError(
            f"cannot reach the Ray cluster at {where}: {exc}. Check the address (`ray status` on the head "
            "node), or run without --ray/--ray-address to use local processes") from exc
    remote = ray.remote(execute)
    pending = {remote.remote(job, root): job for job in jobs}
    outcomes = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        job = pending.pop(ready[0])
        try:
            outcome = ray.get(ready[0])
        except Exception as exc:  # the task's worker died
            outcome = JobOutcome(job.name, "failed", error=f"ray task failed: {exc}")
        outcomes.append(outcome)
        on_done(outcome)
    return outcomes


BACKENDS: dict[str, Backend] = {"local": _run_local, "ray": _run_ray}
PREFLIGHTS: dict[str, Callable[[], Any]] = {"ray": _import_ray}
"""Checks a backend needs before any job runs (its library is installed)."""


def preflight(cfg: RunnerConfig) -> None:
    """Fail now, before any work, when `cfg.backend` is unknown or cannot run here.

    Raises UnknownNameError listing the backends, RayUnavailableError when Ray is not installed.
    """
    if cfg.backend not in BACKENDS:
        raise unknown("runner backend", cfg.backend, list(BACKENDS))
    check = PREFLIGHTS.get(cfg.backend)
    if check is not None:
        check()


def run_jobs(jobs: Sequence[Job], root: Path, cfg: RunnerConfig | None = None,
             on_done: Callable[[JobOutcome], None] | None = None) -> list[JobOutcome]:
    """Run the unfinished `jobs` under results folder `root`; finished ones come back as "skipped".

    Raises UnknownNameError for an unknown backend and RayUnavailableError when Ray is asked for but
    missing or unreachable (before any job runs).
    """
    cfg = cfg or RunnerConfig()
    preflight(cfg)
    names = [job.name for job in jobs]
    if len(set(names)) != len(names):
        raise ExperimentError("two jobs of the sweep share a run folder name; every job needs its own")
    notify = on_done or (lambda outcome: None)
    for job in jobs:
        if is_stale(root, job):  # its checkpoints belong to the old definition: never resume or mix them
            log.warning("job %s was made with other parameters or settings (or its run folder is gone): "
                        "running it again from scratch", job.name)
            shutil.rmtree(job_dir(root, job))
    finished = {job.name for job in jobs if is_finished(root, job)}
    skipped = [JobOutcome(job.name, "skipped", payload=read_result(job_dir(root, job)))
               for job in jobs if job.name in finished]
    todo = [job for job in jobs if job.name not in finished]
    for outcome in skipped:
        notify(outcome)
    if not todo:
        return skipped
    return skipped + BACKENDS[cfg.backend](todo, Path(root), cfg, notify)
