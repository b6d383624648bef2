"""Sensitivity to link lengths (the paper's Table 2): the arm grows, the target stays where it was.

Per robot and link-scale level, against the fixed target of the NOMINAL arm:
- IK/FK error (the paper's baseline): IK on the nominal model, FK of the scaled arm at those angles;
- calibrated IK/FK: link scales identified from noisy observed poses (calibration.kinematic, global
  mode), IK on the calibrated model, FK of the scaled arm;
- lattice floors: the best final error the action set allows within an episode (search), and the
  DP-optimal final error under each reward (reach_stack.lattice);
- DRL error: a fixed-target policy trained on the scaled arm, its greedy final error, for each
  reward x action set, one job per seed. Those episodes end on success at 2 cm, so nothing pays
  them to finish closer; two more variants, `log-distance/fine` and `log-distance/paper`
  ("precise"), ask for each action set's best: the scale-free log-distance reward, episodes that
  succeed only within PRECISE_MARGIN_M of that set's floor, and training that stops at its first
  greedy success (PRECISE_BUDGET at most).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from calibration.kinematic import KinematicConfig, calibrated_description, identify_link_scales
from policies.runtime import RuntimeConfig
from reach_stack.actions import ActionSet, make_action_set
from reach_stack.experiments import tables
from reach_stack.experiments.arms import load_arm, robot_label
from reach_stack.experiments.budgets import TrainBudget, quick_budget, stored_params
from reach_stack.experiments.grid import Experiment, Job, SweepOptions
from reach_stack.experiments.training import run_is_current, train_and_measure
from reach_stack.lattice import ActionLattice, floor_distance_m, solve
from reach_stack.rewards import get_reward
from reach_stack.targets import TargetConfig, fixed_target
from reach_stack.train import TrainConfig
from robots.description import RobotDescription, scaled
from robots.kinematics import Kinematics
from robots.workspace import ee_positions

LEVELS: tuple[float, ...] = (1.0, 1.05, 1.10, 1.15, 1.20)
REWARDS: tuple[str, ...] = ("distance", "paper")
ACTION_SETS: tuple[str, ...] = ("paper", "fine")
NOMINAL_FIXED = "fixed"  # a fixed point in space: the nominal arm's fixed target
FULL_BUDGET = TrainBudget(steps=20_000)
QUICK_BUDGET = quick_budget(300)
PRECISE_REWARD = "log-distance"
PRECISE_ACTION_SETS: tuple[str, ...] = ("fine", "paper")
PRECISE_MARGIN_M = 0.001  # success within 1 mm of the best final error the action set allows
PRECISE_BUDGET = TrainBudget(steps=40_000)
PRECISE_VARIANTS: tuple[str, ...] = tuple(f"{PRECISE_REWARD}/{s}" for s in PRECISE_ACTION_SETS)

# the paper's Table 2 [cm]: link scale -> (DRL error, IK/FK error)
PAPER_TABLE2_CM: dict[float, tuple[float, float]] = {1.05: (0.04, 2.39), 1.10: (0.09, 6.29),
                                                     1.15: (0.03, 10.52), 1.20: (0.10, 13.95)}


def precise_note(variants: list[str]) -> str:
    """The report's note on the precise `variants` (those with results) beside the 2 cm ones."""
    return (f"{' and '.join(f'`{v}`' for v in variants)}: the log-distance reward, episodes succeed (and end) "
            f"within {1000 * PRECISE_MARGIN_M:g} mm of that action set's floor, training stops at its first greedy "
            f"success (at most {PRECISE_BUDGET.steps} env steps in full runs); the other variants' episodes end at "
            f"{100 * TrainConfig().success_threshold_m:g} cm and train {FULL_BUDGET.steps} steps.")


def nominal_fixed_target(desc: RobotDescription, cfg: TargetConfig, rng: np.random.Generator) -> np.ndarray:
    """The nominal arm's fixed target, whatever the arm's link scale (the env's `fixed` mode)."""
    return fixed_target(desc, cfg, rng)


@dataclass(frozen=True)
class KinematicSettings:
    """Calibration data (poses, noise per axis [m]) and lattice search sizes (in steps of each set)."""

    calibration_poses: int = 20
    noise_m: float = 0.001
    paper_radius_steps: int = 12
    fine_box_steps: int = 5
    horizon: int = 75
    success_threshold_m: float = 0.02


def target_of(nominal: RobotDescription) -> np.ndarray:
    """The study's target [m]: the nominal arm's fixed target."""
    return fixed_target(nominal, TargetConfig(), np.random.default_rng(0))


def ik_fk_error_m(ik_model: RobotDescription, true_arm: RobotDescription, target_m: np.ndarray) -> float:
    """IK of `ik_model` (policy joints, from home) for the target, then FK of `true_arm` -> error [m]."""
    solution = Kinematics(ik_model).ik(target_m, joints=list(ik_model.policy_joints))
    reached = Kinematics(true_arm).fk_position(solution.q)
    return float(np.linalg.norm(reached - target_m))


def calibrate(nominal: RobotDescription, true_arm: RobotDescription, rng: np.random.Generator,
              settings: KinematicSettings) -> tuple[RobotDescription, float]:
    """Identify the true arm's link scale (global) from noisy observed poses; (model, factor)."""
    span = np.deg2rad(np.asarray(TargetConfig().span_deg))
    q = np.tile(nominal.home, (settings.calibration_poses, 1))
    joints = list(nominal.policy_joints)
    q[:, joints] += rng.uniform(-span, span, size=(settings.calibration_poses, len(joints)))
    q = np.clip(q, nominal.lower, nominal.upper)
    observed = ee_positions(true_arm, q) + rng.normal(0.0, settings.noise_m, size=(len(q), 3))
    calibration = identify_link_scales(nominal, q, observed, KinematicConfig(mode="global"))
    factor = float(max(calibration.factors, key=lambda f: abs(f - 1.0)))
    return calibrated_description(nominal, calibration), factor


def steps_to_reach(k: np.ndarray, actions: ActionSet) -> np.ndarray:
    """Fewest actions from home to lattice offsets k (N, n_joints) in the set's smallest step.

    With one step size that is sum |k|; with a large step of m small ones, each joint needs
    min(q + r, q + 1 + m - r) moves for |k| = q m + r (overshoot and come back).
    """
    deltas = np.abs(actions.deltas_rad[actions.deltas_rad != 0])
    ratio = int(round(deltas.max() / deltas.min()))
    a = np.abs(k)
    if ratio == 1:
        return a.sum(axis=1)
    q, r = np.divmod(a, ratio)
    per_joint = np.where(r == 0, q, np.minimum(q + r, q + 1 + ratio - r))
    return per_joint.sum(axis=1)


def local_floor_m(true_arm: RobotDescription, target_m: np.ndarray, actions: ActionSet,
                  settings: KinematicSettings) -> float:
    """Best final error [m] of the set's lattice within `fine_box_steps` of the true arm's IK solution,
    among poses reachable from home within the horizon (a local search: the full fine lattice is large)."""
    joints = list(true_arm.policy_joints)
    deltas = np.abs(actions.deltas_rad[actions.deltas_rad != 0])
    step = float(deltas.min())
    solution = Kinematics(true_arm).ik(target_m, joints=joints)
    centre_k = np.rint((solution.q[joints] - true_arm.home[joints]) / step).astype(int)
    centre = true_arm.home.copy()
    centre[joints] += centre_k * step
    around = dataclasses.replace(true_arm, home_rad=tuple(np.clip(centre, true_arm.lower, true_arm.upper)))
    box = ActionLattice(around, actions, settings.fine_box_steps)
    reachable = steps_to_reach(box.k + centre_k, actions) <= settings.horizon
    distances = np.linalg.norm(box.positions_m - target_m, axis=1)
    return float(distances[box.valid & reachable].min())


def paper_lattice(true_arm: RobotDescription, settings: KinematicSettings) -> ActionLattice:
    """The paper set's lattice around home, `paper_radius_steps` steps each way."""
    return ActionLattice(true_arm, make_action_set("paper", len(true_arm.policy_joints)), settings.paper_radius_steps)


def paper_floor_m(true_arm: RobotDescription, target_m: np.ndarray, settings: KinematicSettings) -> float:
    """Best final error [m] the paper set allows within the horizon."""
    return floor_distance_m(paper_lattice(true_arm, settings), target_m, settings.horizon)


def fine_floor_of(true_arm: RobotDescription, target_m: np.ndarray, settings: KinematicSettings) -> float:
    """Best final error [m] the fine set allows near the IK solution (`local_floor_m`)."""
    fine = make_action_set("fine", len(true_arm.policy_joints))
    return local_floor_m(true_arm, target_m, fine, settings)


FloorFn = Callable[[RobotDescription, np.ndarray, KinematicSettings], float]
FLOORS: Mapping[str, FloorFn] = {"paper": paper_floor_m, "fine": fine_floor_of}
"""Action set -> its floor [m] (true arm, target, settings): the report's floor columns and the precise jobs'."""


def lattice_numbers(true_arm: RobotDescription, target_m: np.ndarray, settings: KinematicSettings) -> dict[str, Any]:
    """Floors of both action sets [cm] and the paper set's DP-optimal final error under each reward."""
    lattice = paper_lattice(true_arm, settings)
    optimum = {reward: solve(lattice, target_m, get_reward(reward), gamma=0.95, horizon=settings.horizon,
                             success_threshold_m=settings.success_threshold_m) for reward in REWARDS}
    floors = {f"floor_{name}_cm": 100 * FLOORS[name](true_arm, target_m, settings) for name in ACTION_SETS}
    return {**floors,
            "dp_final_paper_set_cm": {reward: 100 * sol.final_distance_m for reward, sol in optimum.items()}}


def kinematics_job(params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> dict[str, Any]:
    """IK/FK, calibrated IK/FK (one calibration per seed) and lattice numbers of one robot and level."""
    settings = KinematicSettings()
    nominal = load_arm(params["robot"])
    true_arm = nominal if params["level"] == 1.0 else scaled(nominal, params["level"])
    target = target_of(nominal)
    calibrated, factors = [], []
    for seed in range(params["seeds"]):
        model, factor = calibrate(nominal, true_arm, np.random.default_rng(seed), settings)
        calibrated.append(100 * ik_fk_error_m(model, true_arm, target))
        factors.append(factor)
    return {"target_m": target.tolist(), "ik_fk_cm": 100 * ik_fk_error_m(nominal, true_arm, target),
            "calibrated_ik_fk_cm": calibrated, "identified_scale": factors,
            "calibration": dataclasses.asdict(settings), **lattice_numbers(true_arm, target, settings)}


def drl_run(params: Mapping[str, Any]) -> tuple[TrainConfig, Mapping[str, Any], RuntimeConfig]:
    """A DRL job's training run: a fixed-target policy on the scaled arm (config, agent overrides, runtime).
    A precise job's params also carry its success threshold [m] and stop-at-success fraction."""
    budget = TrainBudget.from_dict(params["budget"])
    extra = {key: params[key] for key in ("success_threshold_m", "stop_at_success") if key in params}
    config = budget.train_config(robot=params["robot"], targets=NOMINAL_FIXED, action_set=params["action_set"],
                                 reward=params["reward"], seed=params["seed"], link_scale=params["level"], **extra)
    return config, budget.agent_overrides, budget.runtime


@functools.cache  # a sweep asks once per seed and level; building a lattice takes a moment
def floor_m(robot: str, level: float, action_set: str) -> float:
    """The action set's floor [m] on `robot` with links x`level`, against the study's target."""
    nominal = load_arm(robot)
    true_arm = nominal if level == 1.0 else scaled(nominal, level)
    return FLOORS[action_set](true_arm, target_of(nominal), KinematicSettings())


def precise_recipe(robot: str, level: float, action_set: str) -> dict[str, Any]:
    """TrainConfig fields of the precise recipe on one arm: the log-distance reward, success within
    PRECISE_MARGIN_M of the action set's floor [m], training that stops at its first greedy success."""
    # lattice searches over FK positions: deterministic far below the 1 um this rounds to
    return {"reward": PRECISE_REWARD, "success_threshold_m": round(floor_m(robot, level, action_set)
                                                                    + PRECISE_MARGIN_M, 6),
            "stop_at_success": 1.0}


def drl_jobs(robot: str, level: float, seed: int, quick: bool) -> list[Job]:
    """One cell's DRL jobs for one seed: reward x action set at the 2 cm threshold, then the precise jobs."""
    budget = QUICK_BUDGET if quick else FULL_BUDGET
    cell = {"robot": robot, "level": level, "seed": seed}
    jobs = [Job(f"{robot_label(robot)}/x{level:.2f}/drl-{reward}-{action_set}/s{seed}", drl_job,
                {**cell, "reward": reward, "action_set": action_set, "budget": budget.to_dict()},
                check=partial(run_is_current, drl_run), stored_params=stored_params)
            for reward in REWARDS for action_set in ACTION_SETS]
    for action_set in PRECISE_ACTION_SETS:
        precise = {**cell, "action_set": action_set, **precise_recipe(robot, level, action_set),
                   "budget": (QUICK_BUDGET if quick else PRECISE_BUDGET).to_dict()}
        jobs.append(Job(f"{robot_label(robot)}/x{level:.2f}/drl-{PRECISE_REWARD}-{action_set}/s{seed}", drl_job,
                        precise, check=partial(run_is_current, drl_run), stored_params=stored_params))
    return jobs


def drl_job(params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> dict[str, Any]:
    """Train a fixed-target policy on the scaled arm; its greedy final error against the nominal target."""
    return train_and_measure(*drl_run(params), run_dir)


def stages(options: SweepOptions) -> list[list[Job]]:
    """One stage: the kinematic jobs first (cheap, deterministic), so that a sweep stopped part-way
    still reports every level's IK/FK, calibration and floors, then the DRL grid
    seed x robot x level x (reward x action set, then the precise jobs) (a failed kinematics job does
    not hold it back)."""
    levels = options.levels or LEVELS
    kinematics = [Job(f"{robot_label(robot)}/x{level:.2f}/kinematics", kinematics_job,
                      {"robot": robot, "level": level, "seeds": options.seeds})
                  for robot in options.robots for level in levels]
    # seed-major: a sweep stopped part-way has the same number of seeds in (nearly) every cell
    drl = [job for seed in range(options.seeds) for robot in options.robots for level in levels
           for job in drl_jobs(robot, level, seed, options.quick)]
    return [kinematics + drl]


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Rows per (robot, level): IK/FK, calibrated, floors, DRL mean/std per reward x action set."""
    rows: dict[tuple[str, float], dict[str, Any]] = {}
    for payload in results:
        p, r = payload["params"], payload["result"]
        row = rows.setdefault((p["robot"], p["level"]), {"robot": robot_label(p["robot"]), "level": p["level"],
                                                          "drl": {}})
        if "ik_fk_cm" in r:
            row.update({k: r[k] for k in ("ik_fk_cm", "floor_paper_cm", "floor_fine_cm", "dp_final_paper_set_cm")})
            row["calibrated_ik_fk_cm"] = tables.mean_std(r["calibrated_ik_fk_cm"])
            row["identified_scale"] = tables.mean_std(r["identified_scale"])
        else:
            key = f"{p['reward']}/{p['action_set']}"
            row["drl"].setdefault(key, []).append(r["rollout"]["final_distance_cm"])
    for row in rows.values():
        row["drl"] = {key: tables.mean_std(values) for key, values in sorted(row["drl"].items())}
        paper = PAPER_TABLE2_CM.get(round(row["level"], 2))
        row["paper_cm"] = None if paper is None else {"drl": paper[0], "ik_fk": paper[1]}
    present = [v for v in PRECISE_VARIANTS if any(v in row["drl"] for row in rows.values())]
    return {"rows": [rows[k] for k in sorted(rows)], "notes": [precise_note(present)] if present else []}


def render(summary: dict[str, Any], figures: Path, command: str) -> str:
    """Markdown tables (ours beside the paper's Table 2) and a figure of error vs link scale."""
    return tables.sensitivity_section(summary, figures, command)


EXPERIMENT = Experiment(name="sensitivity", title="Sensitivity to link lengths (Table 2)",
                        default_robots=("puma560", "rv6sl"), stages=stages, summarise=summarise, render=render)
