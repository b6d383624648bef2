"""Both robots with one set of hyper-parameters (the paper's Fig. 1 middle and right)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from reach_stack.experiments import tables
from reach_stack.experiments.arms import robot_label
from reach_stack.experiments.budgets import stored_params
from reach_stack.experiments.curves import CURVE_CHECK, budget_for, curve_job, group_curves
from reach_stack.experiments.grid import Experiment, Job, SweepOptions

ARCH = "drl1"


def stages(options: SweepOptions) -> list[list[Job]]:
    """One run per robot x seed: the same network, preset and budget for every robot."""
    budget = budget_for(options.quick).to_dict()
    return [[Job(f"{robot_label(robot)}/s{seed}", curve_job,
                 {"robot": robot, "arch": ARCH, "seed": seed, "budget": budget},
                 check=CURVE_CHECK, stored_params=stored_params)
             for robot in options.robots for seed in range(options.seeds)]]


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Curves and finals grouped by robot."""
    return group_curves(results, lambda p: robot_label(p["robot"]))


def render(summary: dict[str, Any], figures: Path, command: str) -> str:
    """The curves figure and the finals table."""
    return tables.curves_section(summary, figures, command, "robots",
                                 f"Both robots, one set of hyper-parameters ({ARCH.upper()})")


EXPERIMENT = Experiment(name="robots", title="Both robots, one set of hyper-parameters (Fig. 1 middle, right)",
                        default_robots=("puma560", "rv6sl"), stages=stages, summarise=summarise, render=render)
