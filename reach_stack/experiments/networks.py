"""DRL1 vs DRL2 (the paper's Fig. 1 left): average-reward curves over seeds, final success, wall-clock."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from reach_stack.experiments import tables
from reach_stack.experiments.curves import CURVE_CHECK, budget_for, curve_job, group_curves
from reach_stack.experiments.grid import Experiment, Job, SweepOptions

NETWORKS: tuple[str, ...] = ("drl1", "drl2")


def stages(options: SweepOptions) -> list[list[Job]]:
    """One run per robot x network x seed, same preset and budget."""
    budget = budget_for(options.quick).to_dict()
    return [[Job(f"{robot}/{arch}/s{seed}", curve_job,
                 {"robot": robot, "arch": arch, "seed": seed, "budget": budget}, check=CURVE_CHECK)
             for robot in options.robots for arch in NETWORKS for seed in range(options.seeds)]]


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Curves and finals grouped by robot/network."""
    return group_curves(results, lambda p: f"{p['robot']} {p['arch'].upper()}")


def render(summary: dict[str, Any], figures: Path, command: str) -> str:
    """The curves figure and the finals table."""
    return tables.curves_section(summary, figures, command, "networks", "DRL1 vs DRL2: average reward per epoch",
                                 compare_spread=True)


EXPERIMENT = Experiment(name="networks", title="Network comparison (Fig. 1 left)", default_robots=("puma560",),
                        stages=stages, summarise=summarise, render=render)
