"""DRL1 vs DRL2 (the paper's Fig. 1 left): average-reward curves over seeds, final success, wall-clock.

The paper does not say which task its Fig. 1 trained on; its other experiments keep the target fixed.
The two networks are compared on both: continuous random targets (the harder task, where perception of
the target decides) and the paper's fixed target, each with its own figure and spread check.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from reach_stack.experiments import tables
from reach_stack.experiments.arms import robot_label
from reach_stack.experiments.budgets import TrainBudget, quick_budget, stored_params
from reach_stack.experiments.curves import CURVE_CHECK, budget_for, curve_job, group_curves
from reach_stack.experiments.errors import ExperimentError
from reach_stack.experiments.grid import Experiment, Job, SweepOptions

NETWORKS: tuple[str, ...] = ("drl1", "drl2")


@dataclass(frozen=True)
class Task:
    """A task the networks are compared on: its TrainConfig.targets (None: the training default, random
    targets), its budgets, and the job-name part, label and figure name that keep it apart."""

    targets: str | None
    full: TrainBudget
    quick: TrainBudget
    job_part: str  # inserted after the robot in job names ("" for the random-target jobs, named before)
    label: str
    figure: str


TASKS: dict[str, Task] = {
    "random": Task(targets=None, full=budget_for(False), quick=budget_for(True), job_part="",
                   label="random targets", figure="networks"),
    "fixed": Task(targets="fixed", full=TrainBudget(steps=20_000, eval_episodes=1), quick=quick_budget(300),
                  job_part="fixed-target/", label="the paper's fixed target", figure="networks-fixed-target"),
}


def task_of(params: Mapping[str, Any]) -> str:
    """The TASKS key of a job's parameters. Raises ExperimentError for targets no task has."""
    by_targets = {task.targets: name for name, task in TASKS.items()}
    if params.get("targets") not in by_targets:
        raise ExperimentError(f"a networks job with targets {params.get('targets')!r} belongs to no task "
                              f"({', '.join(TASKS)}): its results folder is from other code; use another --out")
    return by_targets[params.get("targets")]


def stages(options: SweepOptions) -> list[list[Job]]:
    """One run per robot x task x network x seed, the same preset for both networks."""
    jobs = []
    for robot in options.robots:
        for task in TASKS.values():
            budget = (task.quick if options.quick else task.full).to_dict()
            targets = {} if task.targets is None else {"targets": task.targets}
            jobs += [Job(f"{robot_label(robot)}/{task.job_part}{arch}/s{seed}", curve_job,
                         {"robot": robot, "arch": arch, "seed": seed, "budget": budget, **targets},
                         check=CURVE_CHECK, stored_params=stored_params)
                     for arch in NETWORKS for seed in range(options.seeds)]
    return [jobs]


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per task (in TASKS order, those with results): curves and finals grouped by robot/network."""
    out = []
    for name, task in TASKS.items():
        runs = [r for r in results if task_of(r["params"]) == name]
        if runs:
            out.append({"task": name, "label": task.label,
                        **group_curves(runs, lambda p: f"{robot_label(p['robot'])} {p['arch'].upper()}")})
    return {"tasks": out}


def render(summary: dict[str, Any], figures: Path, command: str) -> str:
    """Per task: the curves figure, the finals table and the spread check."""
    return "\n".join(f"**{part['label'].capitalize()}.**\n\n"
                     + tables.curves_section(part, figures, command, TASKS[part["task"]].figure,
                                             f"DRL1 vs DRL2, {part['label']}: average reward per epoch",
                                             compare_spread=True)
                     for part in summary["tasks"])


EXPERIMENT = Experiment(name="networks", title="Network comparison (Fig. 1 left)", default_robots=("puma560",),
                        stages=stages, summarise=summarise, render=render)
