"""The grid of a sweep: jobs, their run folders, which are finished, and the code-version guard.

Layout of a results folder (one per experiment):

    manifest.json                 experiment, code version, options, quick flag
    jobs/<job name>/result.json   one finished job: its parameters, numbers, code version, wall time
    jobs/<job name>/...           whatever the job keeps (a training run folder, plots)

A job whose folder has a result.json of this code version and parameters (read through the job's
`stored_params`, which maps the parameter shape of older results to this code's), and passes the job's own
check (its training runs were made with the settings it would use now), is finished and skipped on a
restart; one that fails either was defined otherwise and is run again from scratch. A folder without
a result.json was interrupted and is handed to the job again (trainings resume from it).
A results folder from another code version is refused unless `rerun` clears it.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from policies.checkpoint import code_version
from reach_stack.experiments.errors import ExperimentError, VersionMismatchError
from robots.files import atomic_write_text

MANIFEST = "manifest.json"
RESULT = "result.json"
JOBS_DIR = "jobs"

TaskFn = Callable[[Mapping[str, Any], Path, Path], dict[str, Any]]
"""(job parameters, the job's run folder, the sweep's jobs folder) -> the job's numbers (plain JSON
types). The jobs folder lets a later stage find an earlier stage's runs by job name."""

CheckFn = Callable[[Mapping[str, Any], Path, Path], bool]
"""(job parameters, the job's run folder, the sweep's jobs folder) -> whether what the folder holds was
made with the settings the job would use now (parameters name a preset version and overrides: a changed
default escapes them) and from the earlier-stage runs there are now."""

ParamsFn = Callable[[Mapping[str, Any]], Mapping[str, Any]]
"""A result.json's stored job parameters -> the same parameters as this code writes them."""


@dataclass(frozen=True)
class Job:
    """One cell of a sweep: `task(params, run_dir, jobs_root)` run in its own folder `jobs/<name>`.

    `task`, `check` and `stored_params` (when given) are module-level functions or `functools.partial`s
    of them, so a job pickles by reference into worker processes. `stored_params` reads the parameters a
    result.json stores in this code's shape before they are compared with `params` (None: as stored).
    """

    name: str
    task: TaskFn
    params: Mapping[str, Any] = field(default_factory=dict)
    check: CheckFn | None = None
    stored_params: ParamsFn | None = None


def job_dir(root: Path, job: Job) -> Path:
    """The run folder of `job` under results folder `root`."""
    return Path(root) / JOBS_DIR / job.name


def read_result(path: Path) -> dict[str, Any] | None:
    """The result.json in folder `path`, or None when there is none (or it is unreadable)."""
    try:
        return json.loads((Path(path) / RESULT).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def is_finished(root: Path, job: Job) -> bool:
    """Whether `job` has a result of this code version, these parameters and current settings."""
    result = read_result(job_dir(root, job))
    return (result is not None and result.get("code_version") == code_version()
            and _same_params(result, job) and _is_current(root, job))


def is_stale(root: Path, job: Job) -> bool:
    """Whether `job`'s folder holds a result of other parameters or settings (the job's definition changed)."""
    result = read_result(job_dir(root, job))
    return result is not None and (not _same_params(result, job) or not _is_current(root, job))


def _same_params(result: Mapping[str, Any], job: Job) -> bool:
    """Whether a result.json holds `job`'s parameters (read through the job's `stored_params`)."""
    stored = result.get("params")
    if job.stored_params is not None and isinstance(stored, Mapping):
        stored = as_json(job.stored_params(stored))
    return stored == as_json(job.params)


def _is_current(root: Path, job: Job) -> bool:
    """The job's own check of its folder (True for a job without one)."""
    return job.check is None or job.check(job.params, job_dir(root, job), Path(root) / JOBS_DIR)


def as_json(value: Any) -> Any:
    """`value` as it reads back from a JSON file such as result.json (tuples become lists, numpy
    scalars plain numbers, ...)."""
    return json.loads(json.dumps(value, default=_plain))


def write_result(run_dir: Path, job: Job, result: Mapping[str, Any], wall_s: float,
                 cpu_s: float | None = None) -> Path:
    """Write the job's result.json atomically (with its parameters, code version, wall time and the CPU
    time of the process that ran it [s]; the CPU time does not count while the machine runs other work)."""
    payload = {"job": job.name, "params": dict(job.params), "code_version": code_version(),
               "wall_s": round(wall_s, 3), "result": dict(result)}
    if cpu_s is not None:
        payload["cpu_s"] = round(cpu_s, 3)
    return atomic_write_text(Path(run_dir) / RESULT, json.dumps(payload, indent=2, default=_plain))


def _plain(value: Any) -> Any:
    """JSON fallback for numpy scalars and arrays."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def open_results(root: Path, experiment: str, options: Mapping[str, Any], rerun: bool = False) -> Path:
    """Prepare results folder `root` for `experiment` and return it.

    A new folder gets a manifest. An existing one must be of the same experiment and code version;
    its manifest then keeps the widest options of its sweeps (`widest_options`), so a run with fewer
    seeds or levels does not hide the results of an earlier, wider one from the report. `rerun` clears
    its jobs and starts over. Raises VersionMismatchError naming both versions, or ExperimentError when
    the folder holds another experiment or cannot be written.
    """
    root = Path(root)
    manifest = read_manifest(root)
    if manifest is not None and not rerun:
        if manifest.get("experiment") != experiment:
            raise ExperimentError(f"{root} holds results of experiment '{manifest.get('experiment')}', "
                                  f"not '{experiment}': choose another --out")
        if manifest.get("code_version") != code_version():
            raise VersionMismatchError(
                f"{root} holds results of reach-stack {manifest.get('code_version')}, this is reach-stack "
                f"{code_version()}: pass --rerun to redo them with {code_version()}, or choose another --out")
        if bool(manifest.get("options", {}).get("quick")) != bool(options.get("quick")):
            kinds = {True: "--quick", False: "full-budget"}
            raise ExperimentError(
                f"{root} holds {kinds[bool(manifest['options'].get('quick'))]} results; this run is "
                f"{kinds[bool(options.get('quick'))]}: never mixed. Choose another --out, or pass --rerun "
                "to replace them")
        options = widest_options(manifest.get("options", {}), options)
    if rerun and (root / JOBS_DIR).exists():
        shutil.rmtree(root / JOBS_DIR)
    try:
        (root / JOBS_DIR).mkdir(parents=True, exist_ok=True)
        payload = {"experiment": experiment, "code_version": code_version(), "options": dict(options)}
        atomic_write_text(root / MANIFEST, json.dumps(payload, indent=2, default=_plain))
    except OSError as exc:
        raise ExperimentError(f"cannot write results folder {root}: {exc.strerror}; choose a writable --out") from exc
    return root


def widest_options(stored: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, Any]:
    """`new` widened by what a folder's earlier sweeps covered: the most seeds, every robot, every level
    (None, the experiment's own levels, covers all)."""
    merged = {**stored, **new}
    if "seeds" in stored and "seeds" in new:
        merged["seeds"] = max(int(stored["seeds"]), int(new["seeds"]))
    if "robots" in stored and "robots" in new:
        merged["robots"] = list(dict.fromkeys([*stored["robots"], *new["robots"]]))
    if "levels" in stored and "levels" in new:
        both = (stored["levels"], new["levels"])
        merged["levels"] = None if None in both else sorted({*both[0], *both[1]})
    return merged


def read_manifest(root: Path) -> dict[str, Any] | None:
    """The manifest of results folder `root`, or None when it has none."""
    try:
        return json.loads((Path(root) / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def read_results(root: Path) -> list[dict[str, Any]]:
    """Every result.json under `root/jobs`, sorted by job name."""
    jobs = Path(root) / JOBS_DIR
    found = [read_result(p.parent) for p in sorted(jobs.rglob(RESULT))] if jobs.is_dir() else []
    return [r for r in found if r is not None]


@dataclass(frozen=True)
class SweepOptions:
    """What a sweep covers: robots, seeds per cell, quick (smoke) budgets, link-scale levels (None: the
    experiment's own)."""

    robots: tuple[str, ...]
    seeds: int = 3
    quick: bool = False
    levels: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ExperimentError(f"--seeds must be at least 1, got {self.seeds}")
        if not self.robots:
            raise ExperimentError("a sweep needs at least one robot")
        if self.levels is not None and any(not (s > 0) for s in self.levels):
            raise ExperimentError(f"link-scale levels must be positive numbers, got {list(self.levels)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain form for the manifest."""
        return {"robots": list(self.robots), "seeds": self.seeds, "quick": self.quick,
                "levels": None if self.levels is None else list(self.levels)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SweepOptions:
        """Inverse of `to_dict` (a manifest's options)."""
        levels = data.get("levels")
        return cls(robots=tuple(data["robots"]), seeds=int(data["seeds"]), quick=bool(data.get("quick")),
                   levels=None if levels is None else tuple(levels))


@dataclass(frozen=True)
class Experiment:
    """One of the paper's experiments as a sweep.

    stages: the job lists to run one after another (a later stage may read an earlier one's folders).
    summarise: result.json payloads -> the experiment's tables (plain JSON).
    render: (summary, figures folder, regenerate command) -> a Markdown section; writes its PNGs.
    """

    name: str
    title: str
    default_robots: tuple[str, ...]
    stages: Callable[[SweepOptions], list[list[Job]]]
    summarise: Callable[[list[dict[str, Any]]], dict[str, Any]]
    render: Callable[[dict[str, Any], Path, str], str]
