"""Running one experiment end to end: check the options, open its results folder, run its stages."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from reach_stack.experiments import get_experiment
from reach_stack.experiments.errors import ExperimentError
from reach_stack.experiments.grid import SweepOptions, open_results
from reach_stack.experiments.runner import JobOutcome, RunnerConfig, preflight, run_jobs
from robots.catalogue import get_robot, list_robots
from robots.user_robot import is_user_robot, resolve_robot, robot_spec

ALL_ROBOTS = "all"


def resolve_robots(spec: str | None, default: Sequence[str]) -> tuple[str, ...]:
    """`None` -> the experiment's default robots; 'all' -> every registered robot; else one name.

    A user robot config comes back as its absolute path (`robots.user_robot.robot_spec`), so every worker
    process resolves the same arm. Raises UnknownRobotError listing the known robots, RobotConfigError for a
    malformed user robot config.
    """
    if spec is None:
        return tuple(default)
    if spec == ALL_ROBOTS:
        return tuple(list_robots())
    if is_user_robot(spec):
        resolve_robot(spec)  # refused here, before any job runs
        return (robot_spec(spec),)
    get_robot(spec)
    return (spec,)


def run_experiment(name: str, options: SweepOptions, out: Path, runner: RunnerConfig | None = None,
                   rerun: bool = False, on_done: Callable[[JobOutcome], None] | None = None) -> list[JobOutcome]:
    """Run every stage of experiment `name` into results folder `out`; a stage runs after the one before
    finished. Raises UnknownNameError, VersionMismatchError, RayUnavailableError (before any job runs),
    and ExperimentError when a stage had failed jobs (the next stage needs them)."""
    experiment = get_experiment(name)
    runner = runner or RunnerConfig()
    preflight(runner)
    stages = experiment.stages(options)
    root = open_results(out, name, options.to_dict(), rerun=rerun)
    outcomes: list[JobOutcome] = []
    for index, jobs in enumerate(stages):
        outcomes += run_jobs(jobs, root, runner, on_done)
        failed = [o for o in outcomes if o.status == "failed"]
        if failed and index + 1 < len(stages):
            raise ExperimentError(f"{len(failed)} job(s) of stage {index + 1} failed (first: {failed[0].name}: "
                                  f"{failed[0].error}); fix it and rerun: finished jobs are skipped")
    return outcomes
