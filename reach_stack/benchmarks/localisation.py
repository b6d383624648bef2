"""`reach-stack bench localisation`: the camera's target estimate against the simulator's truth.

N random targets (the `random` target mode: tool positions of joint offsets around home, the policy's
workspace) are drawn in the mock plant's scene (the rig's target ball, the arm at home, where deploy takes its
first fix) and rendered at 640x480 by the plant's camera; each frame goes through deploy's localiser
(`reach_stack.camera_target.target_localiser`: colour blob, the tangent cone fitted to its outline, the ball's
apparent radius). The camera's calibration is read from `--calibration DIR` (deploy's files, e.g. from
`reach-stack calibrate camera|extrinsics --sim`), or without it is the simulated camera's truth. Reported: how
many targets the camera sees from there (the rest are hidden behind the arm or partly covered: deploy holds the
arm for those), and the error of the seen ones [cm]: median, p90, max, per axis. The targets' seed stream is
its own (default seed 19000); nothing in the localiser was tuned on it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from calibration.sim_capture import TINY_RENDERER_SPHERE_SILHOUETTE, camera_name, sim_camera_truth
from hal.open_arm import plant_description
from hal.sim.scene import CameraConfig, SceneConfig, SimScene
from reach_stack.camera_target import LOCALISATION_SIZE_PX, CameraCalibration, load_camera_calibration, target_localiser
from reach_stack.scene_objects import DEFAULT_RIG, RIGS, TargetBodies, rig_looks
from reach_stack.targets import TargetConfig, random_target
from robots.catalogue import list_robots
from robots.description import RobotDescription
from robots.user_robot import resolve_robot

GOAL_MEDIAN_CM, GOAL_P90_CM = 1.0, 2.0


def truth_calibration(desc: RobotDescription) -> CameraCalibration:
    """The plant camera's true intrinsics (at LOCALISATION_SIZE_PX) and pose, as a calibration."""
    w, h = LOCALISATION_SIZE_PX
    scene = SimScene(desc, SceneConfig(camera=CameraConfig(width_px=w, height_px=h)))
    try:
        intrinsics, extrinsics = sim_camera_truth(scene)
    finally:
        scene.close()
    return CameraCalibration(intrinsics, extrinsics, desc, Path("<simulated camera truth>"))


def bench_localisation(desc: RobotDescription, calibration: CameraCalibration, rig: str, n: int, seed: int,
                       progress: bool = True) -> dict[str, Any]:
    """Localise `n` random targets from `seed` in the plant's scene of `desc`; the figures (lengths in cm)."""
    looks = rig_looks(rig)
    scene = SimScene(desc)  # the mock plant's scene: its camera, the policy's 84x84, rendered larger below
    try:
        bodies = TargetBodies(scene, looks)
        localiser = target_localiser(calibration, looks, TINY_RENDERER_SPHERE_SILHOUETTE)
        rng = np.random.default_rng(seed)
        errors, seconds = [], 0.0
        for _ in tqdm(range(n), disable=None if progress else True, unit="target"):
            target = random_target(desc, TargetConfig(), rng)
            bodies.place(target[None])
            frame = scene.render(*LOCALISATION_SIZE_PX)
            start = time.perf_counter()
            located = localiser.locate(frame)
            seconds += time.perf_counter() - start
            if located is not None:
                errors.append(located.position_m - target)
    finally:
        scene.close()
    err = np.asarray(errors).reshape(-1, 3)
    norm = np.linalg.norm(err, axis=1) * 100
    stats = {"median_cm": float(np.median(norm)), "p90_cm": float(np.percentile(norm, 90)),
             "max_cm": float(norm.max()), "axis_rms_cm": (np.sqrt(np.mean(err**2, axis=0)) * 100).tolist(),
             "axis_mean_cm": (err.mean(axis=0) * 100).tolist()} if len(err) else {}
    return {"robot": desc.name, "rig": rig, "camera": camera_name(scene), "calibration": str(calibration.folder),
            "n_targets": n, "seed": seed, "seen": len(err), "seen_rate": len(err) / n, **stats,
            "localise_ms_mean": 1000 * seconds / n,
            "goal": {"median_cm": GOAL_MEDIAN_CM, "p90_cm": GOAL_P90_CM,
                     "met": bool(stats) and stats["median_cm"] <= GOAL_MEDIAN_CM and stats["p90_cm"] <= GOAL_P90_CM}}


def _text(r: dict[str, Any]) -> str:
    head = (f"{r['robot']} ({r['rig']}, calibration {r['calibration']}): {r['seen']} of {r['n_targets']} targets seen "
            f"from home (seed {r['seed']})")
    if not r["seen"]:
        return head
    return (f"{head}; error median {r['median_cm']:.2f} cm, p90 {r['p90_cm']:.2f} cm, max {r['max_cm']:.2f} cm "
            f"(goal <= {GOAL_MEDIAN_CM:g} / {GOAL_P90_CM:g} cm: {'met' if r['goal']['met'] else 'NOT met'}); per-axis "
            f"RMS {np.round(r['axis_rms_cm'], 2).tolist()} cm; {r['localise_ms_mean']:.1f} ms per frame")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark for each robot and print the figures."""
    results = []
    for name in args.robots:
        desc = plant_description(resolve_robot(name), args.link_scale)
        calibration = (truth_calibration(desc) if args.calibration is None
                       else load_camera_calibration(args.calibration, desc, _camera(desc)))
        results.append(bench_localisation(desc, calibration, args.rig, args.n, args.seed, progress=not args.json))
    print(json.dumps(results) if args.json else "\n".join(_text(r) for r in results))
    return 0


def _camera(desc: RobotDescription) -> str:
    w, h = LOCALISATION_SIZE_PX
    scene = SimScene(desc, SceneConfig(camera=CameraConfig(width_px=w, height_px=h)))
    try:
        return camera_name(scene)
    finally:
        scene.close()


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench localisation`."""
    p = subparsers.add_parser("localisation", help="camera target localisation error against the simulator's truth",
                              description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=200, help="random targets per robot (default 200)")
    p.add_argument("--seed", type=int, default=19000, help="seed of the random targets (default 19000)")
    p.add_argument("--robots", nargs="+", default=list_robots(), metavar="ROBOT",
                   help="catalogue robot names or user robot configs .toml/.json "
                        f"(default: all of {', '.join(list_robots())})")
    p.add_argument("--rig", default=DEFAULT_RIG, choices=sorted(RIGS), help=f"target looks (default {DEFAULT_RIG})")
    p.add_argument("--link-scale", type=float, default=1.0,
                   help="the plant's link-length factor (its camera stays the nominal arm's; default 1)")
    p.add_argument("--calibration", default=None, metavar="DIR",
                   help="calibration folder (intrinsics.json, extrinsics.json) for the robot's camera; one folder, "
                        "so with one robot (default: the simulated camera's truth)")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)
