"""Sim-to-"real": the nominal-model policy deployed through the CAN backend to mock arms with scaled
links, beside the same policy fine-tuned on each scaled arm (in simulation) and deployed again.

Stage 1 trains the nominal policy per robot and seed (fixed target, fine action set) the way the
sensitivity study's precise variant `log-distance/fine` trains: the log-distance reward, success only within
PRECISE_MARGIN_M of the fine set's floor, training that stops at its first greedy success. Stage 2,
per level: deploy it on the scaled mock arm (`reach_stack.deploy`, backend "can", mock motors on a
virtual bus, pybullet plant with the scaled links seen by the nominal arm's camera:
`hal.open_arm.plant_description`), fine-tune it from its weights on the scaled sim arm with the target where
the nominal arm's was (same recipe, that level's floor, a short budget; a training scene, whose camera is
framed from the scaled arm's reach), deploy the fine-tuned policy. The report counts deployed episodes that
end within REACHED_CM.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from hal.errors import HalError
from hal.open_arm import ArmSpec
from policies.checkpoint import checksum, load_checkpoint
from policies.runtime import RuntimeConfig
from reach_stack.deploy import DeployRun, deploy
from reach_stack.env import ReachConfig
from reach_stack.experiments import tables
from reach_stack.experiments.arms import load_arm, robot_label
from reach_stack.experiments.budgets import EXPERIMENT_ORACLE_STOP, TrainBudget, quick_budget, stored_params
from reach_stack.experiments.errors import DeploymentFaultError
from reach_stack.experiments.grid import Experiment, Job, SweepOptions
from reach_stack.experiments.sensitivity import (
    NOMINAL_FIXED,
    PRECISE_MARGIN_M,
    PRECISE_REWARD,
    floor_m,
    ik_fk_error_m,
    precise_recipe,
    target_of,
)
from reach_stack.experiments.training import TRAIN_DIR, run_is_current, train_and_measure
from reach_stack.rollout import Episode
from reach_stack.train import TrainConfig
from reach_stack.training.warm_start import FINE_TUNE_EPSILON_START
from robots.description import scaled
from robots.files import atomic_write_text

ACTION_SET = "fine"
CameraOffset = tuple[tuple[float, float, float], tuple[float, float]]
"""A mock plant camera's (shift [m] along x, y, z; (yaw, pitch) turn [deg]) from the setup's pose."""
NO_CAMERA_OFFSET: CameraOffset = ((0.0, 0.0, 0.0), (0.0, 0.0))
LEVELS: tuple[float, ...] = (1.0, 1.05, 1.10, 1.15, 1.20)  # at 1.0 the only gap is the CAN backend
QUICK_LEVELS: tuple[float, ...] = (1.10,)
FULL = {"nominal": TrainBudget(steps=40_000),
        "finetune": TrainBudget(steps=10_000, eval_every_steps=1_000, checkpoint_every_steps=1_000), "episodes": 5}
QUICK = {"nominal": quick_budget(300), "finetune": quick_budget(100), "episodes": 1}
NOMINAL_STAMP = "nominal.sha256"  # in a transfer job's folder: the nominal weights it started from
FAULT_RETRIES = 2  # reruns of a deployed episode that a fault ended (then the job fails)
REACHED_CM = 100 * TrainConfig().success_threshold_m  # a deployed episode ending this close counts as reached
PLANT_CAMERA = "nominal"
"""Where the mock plant's camera is, a transfer job's parameter: the nominal arm's camera. Results whose
parameters lack it were deployed with the camera framed from the scaled arm's reach, and are not current."""
RECIPE_NOTE = (f"Both policies train like the sensitivity study's `{PRECISE_REWARD}/{ACTION_SET}` variant: the "
               f"{PRECISE_REWARD} reward, "
               f"success only within {1000 * PRECISE_MARGIN_M:g} mm of the fine set's floor on that arm, training "
               "that stops at its first greedy success (in full runs the nominal at most "
               f"{FULL['nominal'].steps} env steps, the fine-tune at most {FULL['finetune'].steps}, "
               f"from the nominal weights with epsilon from {FINE_TUNE_EPSILON_START}, evaluated every "
               f"{FULL['finetune'].eval_every_steps} steps, so that is the fewest it can report). Deployed "
               f"episodes end at the threshold the policy was trained to, or after {ReachConfig().max_steps} steps.")


def nominal_run(params: Mapping[str, Any]) -> tuple[TrainConfig, Mapping[str, Any], RuntimeConfig]:
    """The nominal-model policy's training run (fixed target, fine action set): config, agent overrides,
    runtime."""
    budget = TrainBudget.from_dict(params["budget"])
    config = budget.train_config(robot=params["robot"], targets="fixed", action_set=ACTION_SET, seed=params["seed"],
                                 **_recipe(params))
    return config, budget.agent_overrides, budget.runtime


def nominal_job(params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> dict[str, Any]:
    """Train the nominal-model policy."""
    return train_and_measure(*nominal_run(params), run_dir)


def finetune_run(params: Mapping[str, Any]) -> tuple[TrainConfig, Mapping[str, Any], RuntimeConfig]:
    """A transfer job's fine-tune on the scaled sim arm, target where the nominal arm's was."""
    budget = TrainBudget.from_dict(params["budget"])
    config = budget.train_config(robot=params["robot"], targets=NOMINAL_FIXED, action_set=ACTION_SET,
                                 seed=params["seed"], link_scale=params["level"], **_recipe(params))
    return config, {**budget.agent_overrides, "epsilon_start": FINE_TUNE_EPSILON_START}, budget.runtime


def _recipe(params: Mapping[str, Any]) -> dict[str, Any]:
    """The job's reward, success threshold and stop-at-success (`sensitivity.precise_recipe`)."""
    return {key: params[key] for key in ("reward", "success_threshold_m", "stop_at_success")}


def transfer_current(params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> bool:
    """Whether a transfer job's fine-tune was trained with the settings it would use now, from the
    nominal policy its nominal job holds now (a rerun nominal makes its transfers stale)."""
    recorded = Path(run_dir) / NOMINAL_STAMP
    return (run_is_current(finetune_run, params, run_dir, jobs_root) and recorded.is_file()
            and recorded.read_text().strip() == nominal_checksum(jobs_root, params))


def nominal_checksum(jobs_root: Path, params: Mapping[str, Any]) -> str:
    """The SHA-256 of the nominal policy's weights a transfer job starts from ('' when there is none)."""
    path = nominal_checkpoint(jobs_root, params)
    return checksum(load_checkpoint(path).weights) if path.is_file() else ""


def nominal_checkpoint(jobs_root: Path, params: Mapping[str, Any]) -> Path:
    """The nominal job's latest policy file."""
    return Path(jobs_root) / params["nominal_job"] / TRAIN_DIR / "checkpoints" / "latest.pt"


def deploy_on_mock(checkpoint_path: Path, robot: str, level: float, episodes: int, seed: int,
                   retries: int = FAULT_RETRIES, targets: Sequence[np.ndarray] | None = None,
                   oracle_stop: bool = EXPERIMENT_ORACLE_STOP, seeds: Sequence[int] | None = None,
                   camera: CameraOffset = NO_CAMERA_OFFSET, revisit_guard: bool = False) -> dict[str, Any]:
    """Episodes of a policy on a mock CAN arm whose links are `level` x nominal, through `deploy` (the one
    deployment path); errors [cm] per episode. Episode i starts from seed `seed + i` (`seeds[i]` when given)
    at `targets[i]` [m] (None: every episode at the nominal arm's fixed target); `oracle_stop` also ends it, as
    a success, when the plant's true distance falls below the threshold (else only the policy's stop or the
    step limit do). `camera`: the plant camera's (shift [m], (yaw, pitch) [deg]) from the setup's pose.
    `revisit_guard`: the policy acts behind the revisit guard, as `deploy` runs it by default; else plain
    greedy.

    A fault stops the arm and ends its episode and the deployment; such an episode measures the fault, not the
    policy's reach, so it and the episodes after it are deployed again on a freshly opened arm, each episode at
    most `retries` times more. Each fault, and each arm that did not come up, is kept under "faults". Raises
    DeploymentFaultError when an episode still faults after that.
    """
    checkpoint = load_checkpoint(checkpoint_path, expect={"robot": robot_label(robot)})
    model = load_arm(robot)
    spec = ArmSpec(backend="can", mock=True, link_scale=level, camera_shift_m=camera[0], camera_turn_deg=camera[1])
    seed_of = [seed + i for i in range(episodes)] if seeds is None else [int(s) for s in seeds[:episodes]]
    target_of_ep = ([target_of(model)] * episodes if targets is None
                    else [np.asarray(t, dtype=float) for t in targets[:episodes]])
    done: list[Episode] = []
    faults: list[dict[str, Any]] = []
    while len(done) < episodes:
        first = len(done)
        run = DeployRun(episodes=episodes - first, episode_seeds=tuple(seed_of[first:]),
                        episode_targets_m=tuple(target_of_ep[first:]), targets="fixed",
                        revisit_guard=revisit_guard, oracle_stop=oracle_stop, record=0)
        try:
            deployed = deploy(model, checkpoint, spec, run, threads=1).episodes
        except HalError as exc:  # the load that faulted the last arm can keep a new one from answering in time
            deployed = []
            faults.append({"episode": first, "ended_by": f"fault: the mock arm did not come up: {exc}"})
        for episode in deployed:
            if episode.faulted:
                faults.append({"episode": len(done), "ended_by": episode.ended_by})
            else:
                done.append(episode)
        attempts = sum(f["episode"] == len(done) for f in faults)
        if len(done) < episodes and attempts > retries:
            raise DeploymentFaultError(
                f"episode {len(done)} on the x{level:.2f} mock arm faulted {attempts} times, last: "
                f"{faults[-1]['ended_by']}; a loaded or paused machine starves the mock motors' feedback: rerun "
                "the sweep on a quieter machine (finished jobs are kept)")
    return {"final_distance_cm": [100 * e.final_distance_m for e in done],
            "success": [e.success for e in done], "ended_by": [e.ended_by for e in done], "faults": faults}


def transfer_job(params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> dict[str, Any]:
    """Deploy the nominal policy on the scaled mock arm, fine-tune it on the scaled sim arm, deploy again."""
    robot, level, seed = params["robot"], params["level"], params["seed"]
    nominal = nominal_checkpoint(jobs_root, params)
    stamp, current = Path(run_dir) / NOMINAL_STAMP, nominal_checksum(jobs_root, params)
    if stamp.is_file() and stamp.read_text().strip() != current and (Path(run_dir) / TRAIN_DIR).exists():
        shutil.rmtree(Path(run_dir) / TRAIN_DIR)  # a fine-tune begun from an earlier nominal policy
    atomic_write_text(stamp, current + "\n")
    before = deploy_on_mock(nominal, robot, level, params["episodes"], seed)
    weights = load_checkpoint(nominal, expect={"robot": robot_label(robot)}).weights
    tuned = train_and_measure(*finetune_run(params), run_dir, init_weights=weights)
    after = deploy_on_mock(Path(tuned["checkpoint"]), robot, level, params["episodes"], seed)
    return {"nominal_policy": before, "finetuned_policy": after, "finetune": tuned}


def stages(options: SweepOptions) -> list[list[Job]]:
    """Stage 1: nominal runs per robot x seed; stage 2: transfer per robot x level x seed."""
    plan = QUICK if options.quick else FULL
    levels = options.levels or (QUICK_LEVELS if options.quick else LEVELS)
    first, second = [], []
    for robot in options.robots:
        for seed in range(options.seeds):
            name = f"{robot_label(robot)}/nominal/s{seed}"
            first.append(Job(name, nominal_job, {"robot": robot, "seed": seed, "budget": plan["nominal"].to_dict(),
                                                 **precise_recipe(robot, 1.0, ACTION_SET)},
                             check=partial(run_is_current, nominal_run), stored_params=stored_params))
            second += [Job(f"{robot_label(robot)}/x{level:.2f}/s{seed}", transfer_job,
                           {"robot": robot, "level": level, "seed": seed, "nominal_job": name,
                            "episodes": plan["episodes"], "budget": plan["finetune"].to_dict(),
                            "plant_camera": PLANT_CAMERA, **precise_recipe(robot, level, ACTION_SET)},
                           check=transfer_current, stored_params=stored_params)
                       for level in levels]
    return [first, second]


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per robot and level: final error [cm] of both policies on the mock arm (mean ± std over the episodes of
    every seed), the share of episodes within REACHED_CM, the fine set's floor, the fine-tune's env steps and
    how many deployed attempts a fault ended and were run again."""
    cells: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for payload in results:
        if "level" in payload["params"]:
            cells.setdefault((payload["params"]["robot"], payload["params"]["level"]), []).append(payload)
    rows = []
    for (robot, level), payloads in sorted(cells.items()):
        def pooled(which: str, key: str, payloads=payloads) -> list[float]:
            return [float(v) for p in payloads for v in p["result"][which][key]]

        nominal, tuned = pooled("nominal_policy", "final_distance_cm"), pooled("finetuned_policy", "final_distance_cm")
        rows.append({"robot": robot_label(robot), "level": level, "seeds": len(payloads),
                     "floor_fine_cm": 100 * floor_m(robot, level, ACTION_SET),
                     "nominal_cm": tables.mean_std(nominal), "nominal_reached": _reached(nominal),
                     "finetuned_cm": tables.mean_std(tuned), "finetuned_reached": _reached(tuned),
                     "finetune_steps": tables.mean_std([float(p["result"]["finetune"]["env_steps"])
                                                        for p in payloads]),
                     "finetune_budget": payloads[0]["params"]["budget"]["steps"],
                     "faults_rerun": sum(len(p["result"][which].get("faults", [])) for p in payloads
                                         for which in ("nominal_policy", "finetuned_policy")),
                     "ik_fk_cm": _ik_fk_cm(robot, level)})
    return {"rows": rows, "reached_cm": REACHED_CM, "recipe": RECIPE_NOTE}


def _reached(final_cm: list[float]) -> float:
    """Fraction of deployed episodes that ended within REACHED_CM."""
    return float(np.mean([d < REACHED_CM for d in final_cm]))


def _ik_fk_cm(robot: str, level: float) -> float:
    """The open-loop baseline [cm]: IK on the nominal model, FK of the arm scaled by `level`."""
    nominal = load_arm(robot)
    return 100 * ik_fk_error_m(nominal, scaled(nominal, level), target_of(nominal))


def render(summary: dict[str, Any], figures: Path, command: str) -> str:
    """The transfer table."""
    return tables.sim_to_real_section(summary, figures, command) + f"\nRegenerate: `{command}`\n"


EXPERIMENT = Experiment(name="sim-to-real", title='Sim-to-"real": nominal vs fine-tuned policy on scaled mock CAN arms',
                        default_robots=("puma560", "rv6sl"), stages=stages, summarise=summarise, render=render)
