"""Closed-loop transfer: shipped policies deployed through the CAN backend to mock arms whose links differ
from the model, on random targets, beside IK/FK on the nominal and on a calibrated model.

Per robot, link-scale level and seed, one job deploys one policy file (`POLICIES`: the shipped robust policy,
trained under domain randomisation, and the nominal policy of the same recipe trained without it) for
`episodes` episodes to a mock CAN arm with links x level (mock motors on a virtual bus, pybullet plant seen by
the nominal arm's camera, moved and turned per seed from its calibrated pose by up to CAMERA_SHIFT_M and
CAMERA_TURN_DEG: `hal.open_arm.plant_description`), behind the revisit guard as `deploy` runs it. Episodes
end on the policy's own stop or at the step limit, never on a distance; the plant's true distance only scores
them. Episode i of seed s starts from `SeedStream(Purpose.TRANSFER, s).seed(i)` at a random target drawn from
that seed in the nominal model's workspace (a real user places targets where the model says the arm
reaches); no training stream shares one. The same targets score the open-loop baselines: IK on the nominal
model, FK of the scaled arm; IK on the model a kinematic calibration identified from 20 noisy poses of the
scaled arm (`sensitivity.calibrate`); and IK on the nominal model at the target the moved camera localises.

Statistics are per seed (each seed an independent target stream): success rate and median final error per
seed, then mean and spread over seeds; repeated identical episodes are never counted as n. The job
parameters hold each policy file's SHA-256, so a new file makes its jobs run again.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from calibration.sim_capture import TINY_RENDERER_SPHERE_SILHOUETTE
from hal.open_arm import ArmSpec, spec_plant
from hal.sim.scene import SimScene
from reach_stack.benchmarks.localisation import truth_calibration
from reach_stack.camera_target import LOCALISATION_SIZE_PX, target_localiser
from reach_stack.experiments import tables
from reach_stack.experiments.arms import load_arm, robot_label
from reach_stack.experiments.errors import ExperimentError
from reach_stack.experiments.grid import Experiment, Job, SweepOptions
from reach_stack.experiments.sensitivity import PAPER_TABLE2_CM, KinematicSettings, calibrate, ik_fk_error_m
from reach_stack.experiments.sim_to_real import deploy_on_mock
from reach_stack.policy_files import PRETRAINED_DIR
from reach_stack.scene_objects import TargetBodies, rig_looks
from reach_stack.seeds import Purpose, SeedStream
from reach_stack.targets import TargetConfig, random_target
from reach_stack.train import TrainConfig
from robots.description import RobotDescription, scaled
from robots.kinematics import Kinematics

LEVELS: tuple[float, ...] = (0.90, 1.00, 1.10, 1.20)
QUICK_LEVELS: tuple[float, ...] = (1.10,)
EPISODES = {"full": 10, "quick": 1}  # per seed and cell
NOMINAL_DIR = PRETRAINED_DIR / "nominal"
POLICIES: dict[str, str] = {
    "robust": "the shipped policy (reach_stack/pretrained/ROBOT.pt), trained under domain randomisation",
    "nominal": "the same recipe without randomisation (reach_stack/pretrained/nominal/ROBOT.pt)",
}
REACHED_CM = 100 * TrainConfig().success_threshold_m
CALIBRATION_SEED = 4_400  # the calibration poses' noise: one fixed draw per level, never a target seed
CAMERA_SEED = 5_500  # the plant camera's offset per seed: its own draw, never a target seed
CAMERA_SHIFT_M = 0.02  # the plant camera moves up to this along each axis from its calibrated pose [m]
CAMERA_TURN_DEG = 2.0  # and turns up to this in yaw and pitch [deg]
GOAL_SUCCESS = 0.9  # the closed-loop issue's goal at every level
BASELINES = ("ik_nominal", "ik_calibrated", "ik_camera")  # open-loop controllers scored on each job's targets
ERROR_FLOOR_CM = 0.05  # the error figure's floor: half a millimetre is a hit at any scale the table shows
REVISIT_GUARD = True  # the policies act as `deploy` runs them by default: behind the revisit guard
RIG = "stand-v1"  # the shipped policies' rig: the target the camera localises for the IK baseline


def policy_file(policy: str, robot: str) -> Path:
    """The file of `policy` (a POLICIES key) for catalogue `robot`. Raises KeyError for another key."""
    if policy not in POLICIES:
        raise KeyError(f"unknown transfer policy {policy!r}; known: {', '.join(POLICIES)}")
    return (PRETRAINED_DIR if policy == "robust" else NOMINAL_DIR) / f"{robot}.pt"


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The episode seeds of seed `seed`'s target stream (Purpose.TRANSFER)."""
    stream = SeedStream(Purpose.TRANSFER, seed)
    return [stream.seed(i) for i in range(episodes)]


def camera_offset(seed: int) -> dict[str, list[float]]:
    """The plant camera's offset from its calibrated pose for seed `seed` (one draw per seed, the same at every
    level and for every controller): shift [m] per axis within CAMERA_SHIFT_M, yaw and pitch [deg] within
    CAMERA_TURN_DEG."""
    rng = np.random.default_rng([CAMERA_SEED, seed])
    return {"shift_m": [round(float(v), 4) for v in rng.uniform(-CAMERA_SHIFT_M, CAMERA_SHIFT_M, 3)],
            "turn_deg": [round(float(v), 3) for v in rng.uniform(-CAMERA_TURN_DEG, CAMERA_TURN_DEG, 2)]}


def episode_targets(robot: str, seeds: list[int]) -> list[np.ndarray]:
    """One random target [m] per episode seed, in the nominal model's workspace (the env's sampler)."""
    model = load_arm(robot)
    return [random_target(model, TargetConfig(), np.random.default_rng(s)) for s in seeds]


def baselines_cm(robot: str, level: float, targets: list[np.ndarray],
                 camera: Mapping[str, list[float]] | None = None) -> dict[str, list[float | None]]:
    """Open-loop final errors [cm] on the arm with links x `level`: IK on the nominal model at the true target,
    IK on the model calibrated from noisy poses of the scaled arm, and IK on the nominal model at the target the
    plant's camera (moved by `camera` from its calibrated pose) localises (`camera_localised_cm`)."""
    nominal = load_arm(robot)
    true_arm = scaled(nominal, level)
    calibrated, _ = calibrate(nominal, true_arm, np.random.default_rng(CALIBRATION_SEED), KinematicSettings())
    return {"ik_nominal": [100 * ik_fk_error_m(nominal, true_arm, t) for t in targets],
            "ik_calibrated": [100 * ik_fk_error_m(calibrated, true_arm, t) for t in targets],
            **camera_localised_cm(nominal, level, targets, camera or {"shift_m": [0.0] * 3, "turn_deg": [0.0] * 2})}


def camera_localised_cm(nominal: RobotDescription, level: float, targets: list[np.ndarray],
                        camera: Mapping[str, list[float]]) -> dict[str, list[float | None]]:
    """Per target, as deploy's `--calibration` finds it: the ball of RIG rendered at 640x480 by the plant's
    camera (links x `level`, the camera moved by `camera`, the arm at home), localised with the calibration of
    the camera where the setup puts it (`bench localisation`'s truth calibration). "localisation_cm": the
    estimate's error; "ik_camera": IK on the nominal model at the estimate, FK of the scaled arm, against the
    true target. None for a target the camera does not see (deploy would hold the arm)."""
    looks = rig_looks(RIG)
    plant = spec_plant(nominal, ArmSpec(link_scale=level, camera_shift_m=tuple(camera["shift_m"]),
                                        camera_turn_deg=tuple(camera["turn_deg"])))
    localiser = target_localiser(truth_calibration(nominal), looks, TINY_RENDERER_SPHERE_SILHOUETTE)
    true_arm = scaled(nominal, level)
    located, reached = [], []
    scene = SimScene(plant)
    try:
        bodies = TargetBodies(scene, looks)
        for target in targets:
            bodies.place(np.asarray(target)[None])
            found = localiser.locate(scene.render(*LOCALISATION_SIZE_PX))
            if found is None:
                located.append(None)
                reached.append(None)
                continue
            estimate = np.asarray(found.position_m)
            located.append(100 * float(np.linalg.norm(estimate - target)))
            solution = Kinematics(nominal).ik(estimate, joints=list(nominal.policy_joints))
            reached.append(100 * float(np.linalg.norm(Kinematics(true_arm).fk_position(solution.q) - target)))
    finally:
        scene.close()
    return {"localisation_cm": located, "ik_camera": reached}


def transfer_job(params: Mapping[str, Any], run_dir: Path, jobs_root: Path) -> dict[str, Any]:
    """Deploy one policy on the scaled mock arm for the seed's episodes; the baselines on the same targets."""
    robot, level = params["robot"], float(params["level"])
    seeds = episode_seeds(int(params["seed"]), int(params["episodes"]))
    targets = episode_targets(robot, seeds)
    camera = params["camera"]
    deployed = deploy_on_mock(policy_file(params["policy"], robot_label(robot)), robot, level, len(seeds),
                              seed=0, targets=targets, oracle_stop=False, seeds=seeds,
                              camera=(tuple(camera["shift_m"]), tuple(camera["turn_deg"])),
                              revisit_guard=bool(params["revisit_guard"]))
    return {"policy": deployed, "targets_m": [t.tolist() for t in targets], "episode_seeds": seeds,
            **baselines_cm(robot, level, targets, camera)}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


def stages(options: SweepOptions) -> list[list[Job]]:
    """One stage: robot x policy x level x seed, for the policies whose files are there."""
    levels = options.levels or (QUICK_LEVELS if options.quick else LEVELS)
    episodes = EPISODES["quick" if options.quick else "full"]
    jobs = []
    for robot in options.robots:
        label = robot_label(robot)
        files = {policy: policy_file(policy, label) for policy in POLICIES}
        if not any(path.is_file() for path in files.values()):
            listed = ", ".join(map(str, files.values()))
            raise ExperimentError(f"no policy to transfer for robot '{label}': none of {listed} exists; the "
                                  "experiment deploys the shipped policies of the catalogue arms")
        for policy, path in files.items():
            digest = _sha256(path)
            if not digest:
                continue
            jobs += [Job(f"{label}/{policy}/x{level:.2f}/s{seed}", transfer_job,
                         {"robot": robot, "policy": policy, "policy_sha256": digest, "level": level, "seed": seed,
                          "episodes": episodes, "camera": camera_offset(seed), "revisit_guard": REVISIT_GUARD})
                     for level in levels for seed in range(options.seeds)]
    return [jobs]


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per robot and level, per controller (each policy and BASELINES): the success rate (< REACHED_CM at the
    end; a target the camera did not see counts as missed) and the median final error [cm] of the episodes
    that ran, per seed, as mean ± std over seeds; the camera's target error (`_localisation`)."""
    cells: dict[tuple[str, float], dict[str, dict[int, list[float]]]] = {}
    located: dict[tuple[str, float], dict[int, list[float | None]]] = {}
    faults: dict[tuple[str, float], int] = {}
    for payload in results:
        p, r = payload["params"], payload["result"]
        key = (robot_label(p["robot"]), float(p["level"]))
        cell = cells.setdefault(key, {})
        cell.setdefault(f"policy:{p['policy']}", {})[p["seed"]] = r["policy"]["final_distance_cm"]
        for baseline in BASELINES:  # the same targets in every policy's job
            cell.setdefault(baseline, {})[p["seed"]] = r[baseline]
        located.setdefault(key, {})[p["seed"]] = r["localisation_cm"]
        faults[key] = faults.get(key, 0) + len(r["policy"].get("faults", []))
    rows = []
    for (robot, level), cell in sorted(cells.items()):
        controllers = {}
        for name, per_seed in sorted(cell.items()):
            seeds = sorted(per_seed)
            medians = [float(np.median(got)) for s in seeds if (got := [v for v in per_seed[s] if v is not None])]
            controllers[name] = {
                "seeds": len(seeds), "episodes": sum(len(per_seed[s]) for s in seeds),
                "success": tables.mean_std([_reached(per_seed[s]) for s in seeds]),
                "median_cm": tables.mean_std(medians) if medians else None}
        rows.append({"robot": robot, "level": level, "controllers": controllers,
                     "localisation": _localisation(located[(robot, level)]), "faults_rerun": faults[(robot, level)]})
    return {"rows": rows, "reached_cm": REACHED_CM, "goal_success": GOAL_SUCCESS, "policies": POLICIES}


def _reached(final_cm: list[float | None]) -> float:
    """The share of episodes that ended within REACHED_CM (None: the target was not seen, so not reached)."""
    return float(np.mean([v is not None and v < REACHED_CM for v in final_cm]))


def _localisation(per_seed: Mapping[int, list[float | None]]) -> dict[str, Any]:
    """The camera's target error [cm] over the targets it saw (each target once: one job per seed is enough,
    the others repeat it) and the share it saw."""
    values = [v for s in sorted(per_seed) for v in per_seed[s]]
    seen = np.asarray([v for v in values if v is not None], dtype=float)
    return {"targets": len(values), "seen_rate": len(seen) / max(len(values), 1),
            "median_cm": float(np.median(seen)) if seen.size else None,
            "p90_cm": float(np.percentile(seen, 90)) if seen.size else None}


CONTROLLER_LABELS = {"policy:robust": "robust policy (shipped)", "policy:nominal": "nominal-trained policy",
                     "ik_nominal": "IK/FK, nominal model, true target",
                     "ik_calibrated": "IK/FK, calibrated model, true target",
                     "ik_camera": "IK/FK, nominal model, camera-localised target"}


def render(summary: dict[str, Any], figures: Path, command: str) -> str:
    """The transfer tables and figures per robot."""
    parts = [f"Deployed through the CAN backend to mock arms whose links are the level x nominal (mock motors on a "
             f"virtual bus, pybullet plant seen by the nominal arm's camera, moved per seed by up to "
             f"{100 * CAMERA_SHIFT_M:g} cm per axis and turned by up to {CAMERA_TURN_DEG:g} deg in yaw and pitch from "
             f"its calibrated pose), random targets placed in the nominal "
             f"model's workspace. The policies act behind the revisit guard (deploy's default); their episodes end on "
             f"the policy's own stop or at the step limit; the plant's "
             f"true distance only scores them. IK/FK rows: open loop on the same targets. Success: final error < "
             f"{summary['reached_cm']:g} cm; each cell is mean ± std over seeds of the per-seed rate or median "
             f"(each seed its own target stream). Policies: "
             + "; ".join(f"{k}: {v}" for k, v in summary["policies"].items()) + ".\n"]
    for robot in sorted({r["robot"] for r in summary["rows"]}):
        rows = [r for r in summary["rows"] if r["robot"] == robot]
        names = [n for n in CONTROLLER_LABELS if any(n in r["controllers"] for r in rows)]
        header = ["link scale"] + [f"{CONTROLLER_LABELS[n]}: reached / median cm" for n in names] + \
                 ["camera's target error: median / p90 cm (seen)", "seeds x episodes", "fault reruns"]
        body = []
        for r in rows:
            cells = [f"{_percent(r['controllers'][n]['success'])} / {tables.fmt(r['controllers'][n]['median_cm'])}"
                     if n in r["controllers"] else "-" for n in names]
            any_policy = next((r["controllers"][n] for n in names if n.startswith("policy:") and n in r["controllers"]),
                              r["controllers"][names[0]])
            loc = r["localisation"]
            body.append([f"{r['level']:.2f}", *cells,
                         f"{tables.fmt(loc['median_cm'])} / {tables.fmt(loc['p90_cm'])} ({loc['seen_rate']:.0%})",
                         f"{any_policy['seeds']} x "
                         f"{any_policy['episodes'] // max(any_policy['seeds'], 1)}", str(r["faults_rerun"])])
        # the share figure leaves out IK/FK at the true target on the nominal model: 0 % or 100 %, the table has it
        reached = [n for n in names if n != "ik_nominal"]
        success_png = _plot(rows, reached, "success", figures / f"transfer_success_{robot}.png", robot, summary)
        error_png = _plot(rows, names, "median_cm", figures / f"transfer_error_{robot}.png", robot, summary)
        parts += [f"### {robot}\n", tables.markdown_table(header, body) + "\n",
                  tables.figure_block(success_png, f"{robot}: share of random targets reached per link scale",
                                      command),
                  tables.figure_block(error_png, f"{robot}: median final error per link scale (log scale)", command)]
    return "\n".join(parts) + f"\nRegenerate: `{command}`\n"


def _percent(stat: Mapping[str, Any]) -> str:
    """A success rate's mean ± std over seeds in percent."""
    return f"{100 * stat['mean']:.0f} ± {100 * stat['std']:.0f} %" if stat["n"] > 1 else f"{100 * stat['mean']:.0f} %"


def _plot(rows: list[dict[str, Any]], names: list[str], key: str, path: Path, robot: str,
          summary: dict[str, Any]) -> Path:
    """Success rate or median error [cm] against link scale, one line per controller (error bars: std over
    seeds), the goal (success) or the threshold and the paper's IK/FK errors (error) as references; the legend
    outside the axes."""
    plt = tables.plt
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    levels = [r["level"] for r in rows]
    for name in names:
        pts = [(r["level"], r["controllers"][name][key]) for r in rows
               if name in r["controllers"] and r["controllers"][name][key] is not None]
        means = np.asarray([p[1]["mean"] for p in pts], dtype=float)
        spread = np.asarray([p[1]["std"] for p in pts], dtype=float)
        if key == "median_cm":  # an exact model's sub-millimetre errors sit on the axis floor, not decades below
            spread = np.where(means < ERROR_FLOOR_CM, 0.0, spread)
            means = np.maximum(means, ERROR_FLOOR_CM)
        ax.errorbar([p[0] for p in pts], means, yerr=spread, marker="o", capsize=3, label=CONTROLLER_LABELS[name])
    if key == "success":
        ax.axhline(summary["goal_success"], color="grey", ls="--", lw=1, label=f"goal {summary['goal_success']:.0%}")
        ax.set_ylim(-0.03, 1.03)
        ax.set_ylabel(f"share < {summary['reached_cm']:g} cm")
    else:
        ax.set_yscale("log")
        ax.axhline(summary["reached_cm"], color="grey", ls="--", lw=1, label=f"threshold {summary['reached_cm']:g} cm")
        if robot == "puma560":
            paper = sorted(PAPER_TABLE2_CM.items())
            ax.plot([s for s, _ in paper], [v[1] for _, v in paper], "kx", ls="none",
                    label="paper Table 2: IK/FK (fixed target)")
        ax.set_ylim(bottom=0.8 * ERROR_FLOOR_CM)
        ax.set_ylabel(f"median final error [cm]\n(below {ERROR_FLOOR_CM:g} cm: drawn at {ERROR_FLOOR_CM:g})")
    ax.set_xlabel("link scale of the arm (model: x1.00)")
    ax.set_xticks(levels)
    ax.set_title(robot)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    return tables.save_figure(fig, path)


EXPERIMENT = Experiment(name="transfer", title="Closed-loop transfer: shipped policies on mock CAN arms with other "
                                               "links, random targets, declared stops",
                        default_robots=("puma560", "rv6sl"), stages=stages, summarise=summarise, render=render)
