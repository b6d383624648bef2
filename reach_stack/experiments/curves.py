"""Reward-curve runs (the paper's Fig. 1): one training run per job, grouped and averaged by label."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from policies.runtime import RuntimeConfig
from reach_stack.experiments import tables
from reach_stack.experiments.budgets import TrainBudget, quick_budget
from reach_stack.experiments.training import run_is_current, train_and_measure
from reach_stack.train import TrainConfig

FULL_BUDGET = TrainBudget(steps=30_000, eval_episodes=20)
QUICK_BUDGET = quick_budget(300)


def budget_for(quick: bool) -> TrainBudget:
    """The quick or the full budget of a curve run."""
    return QUICK_BUDGET if quick else FULL_BUDGET


def curve_run(params: Mapping[str, Any]) -> tuple[TrainConfig, Mapping[str, Any], RuntimeConfig]:
    """A curve job's training run (robot, arch, seed, and targets when given: otherwise the default task;
    the default preset): config, agent overrides, runtime."""
    budget = TrainBudget.from_dict(params["budget"])
    targets = {"targets": params["targets"]} if "targets" in params else {}
    config = budget.train_config(robot=params["robot"], arch=params["arch"], seed=params["seed"], **targets)
    return config, budget.agent_overrides, budget.runtime


def curve_job(params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> dict[str, Any]:
    """Train one run and keep its curve."""
    return train_and_measure(*curve_run(params), run_dir)


def group_curves(results: list[dict[str, Any]], label_of: Any) -> dict[str, Any]:
    """Group result payloads by `label_of(params)`: mean/min/max reward curve over seeds and final numbers."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for payload in results:
        groups.setdefault(label_of(payload["params"]), []).append(payload["result"])
    out = []
    for label, runs in sorted(groups.items()):
        length = min(len(r["curve"]) for r in runs)
        returns = np.array([[_nan(row["avg_episode_return"]) for row in r["curve"][:length]] for r in runs])
        epochs = [row["epoch"] for row in runs[0]["curve"][:length]]
        with warnings.catch_warnings():  # an epoch without a finished episode is NaN: that is expected
            warnings.simplefilter("ignore", RuntimeWarning)
            curve = {"epoch": epochs, "mean": _list(np.nanmean(returns, 0)), "min": _list(np.nanmin(returns, 0)),
                     "max": _list(np.nanmax(returns, 0))} if length else {"epoch": [], "mean": [], "min": [],
                                                                          "max": []}
        out.append({"label": label, "seeds": len(runs), "curve": curve,
                    "success": tables.mean_std([r["last_eval"]["success_rate"] for r in runs]),
                    "final_distance_cm": tables.mean_std([r["last_eval"]["final_distance_cm_mean"] for r in runs]),
                    "wall_s": tables.mean_std([r["wall_s"] for r in runs]),
                    "last_return": _last_returns(runs)})
    return {"groups": out}


def _last_returns(runs: list[dict[str, Any]]) -> dict[str, float | int] | None:
    """mean_std over runs of each run's last finite epoch return; None when no run has one."""
    last = [next((row["avg_episode_return"] for row in reversed(r["curve"]) if row["avg_episode_return"] is not None),
                 None) for r in runs]
    found = [v for v in last if v is not None]
    return tables.mean_std(found) if found else None


def _nan(value: float | None) -> float:
    return np.nan if value is None else float(value)


def _list(values: np.ndarray) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in values]


CURVE_CHECK = partial(run_is_current, curve_run)
"""The check of a curve job (`grid.Job.check`): its run was made with the settings it would use now."""
