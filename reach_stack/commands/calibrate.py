"""`reach-stack calibrate camera|extrinsics|kinematics`: calibrate from files or from the sim.

Each target writes one versioned result file (calibration.files) only when the calibration
succeeded, and prints a short report (residuals, used / rejected inputs; with --sim also the error
against the sim's ground truth), as text or with --json as one JSON object.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError
from calibration.extrinsics import ExtrinsicsConfig, estimate_extrinsics, pose_error
from calibration.files import load_intrinsics, save_result
from calibration.intrinsics import (
    DISTORTION_MODELS,
    ChessboardSpec,
    IntrinsicsConfig,
    calibrate_intrinsics,
    load_images,
)
from calibration.kinematic import MODES, KinematicConfig, identify_link_scales
from calibration.localisation import BlobDetectorConfig, detect_blob
from reach_stack.cli_args import nonneg_float, nonneg_int, positive_float, positive_int
from robots.description import scaled
from robots.user_robot import resolve_robot
from robots.workspace import ee_positions, flange_poses, sample_joint_configurations


def _sim_scene(args: argparse.Namespace):
    """The robot's simulated camera at --width x --height: the camera of its mock and sim plants, whatever their
    link scale (hal.open_arm.plant_description), so one calibration serves them all."""
    from calibration.sim_capture import calibration_scene_config
    from hal.sim.scene import SimScene

    return SimScene(resolve_robot(args.robot), calibration_scene_config(args.width, args.height))


def _rejected(rejected) -> list[dict[str, str]]:
    return [{"name": r.name, "reason": r.reason} for r in rejected]


# ---------------------------------------------------------------------------------------- camera
def _camera(args: argparse.Namespace) -> dict[str, Any]:
    spec = ChessboardSpec.parse(args.board, args.square_m)
    config = IntrinsicsConfig(min_images=args.min_images, distortion=args.distortion)
    truth = None
    if args.sim:
        from calibration.sim_capture import SimCaptureConfig, camera_name, render_chessboard_views, sim_camera_truth

        scene = _sim_scene(args)
        try:
            images = render_chessboard_views(scene, args.n_images, np.random.default_rng(args.seed),
                                             SimCaptureConfig(board=spec))
            names = [f"sim view {i}" for i in range(len(images))]
            camera = args.camera or camera_name(scene)
            truth, _ = sim_camera_truth(scene)
        finally:
            scene.close()
    else:
        names, images = load_images(args.images)
        camera = args.camera or Path(args.images).resolve().name
    result = calibrate_intrinsics(images, spec, camera, config, names)
    intr = result.intrinsics
    report: dict[str, Any] = {
        "camera": camera, "image_size_px": [intr.width_px, intr.height_px],
        "fx_px": intr.fx_px, "fy_px": intr.fy_px, "cx_px": intr.cx_px, "cy_px": intr.cy_px,
        "distortion": list(intr.distortion), "rms_reprojection_px": result.rms_px,
        "focal_std_px": list(result.focal_std_px), "used": len(result.used), "rejected": _rejected(result.rejected),
    }
    if truth is not None:
        report["truth_error"] = {
            "fx_rel": intr.fx_px / truth.fx_px - 1, "fy_rel": intr.fy_px / truth.fy_px - 1,
            "cx_px": intr.cx_px - truth.cx_px, "cy_px": intr.cy_px - truth.cy_px,
        }
    save_result(args.output, intr, report)
    return report


# ---------------------------------------------------------------------------------------- extrinsics
def _marker_pixels(images: list[np.ndarray], rgb: tuple[float, float, float]) -> np.ndarray:
    px = np.full((len(images), 2), np.nan)
    for i, image in enumerate(images):
        blob = detect_blob(image, BlobDetectorConfig(rgb=rgb))
        if blob is not None:
            px[i] = blob.centre_px
    return px


def _poses_file(folder: Path) -> tuple[list[str], np.ndarray, list[np.ndarray]]:
    path = folder / "poses.json"
    if not path.is_file():
        raise CalibrationError(
            f"'{folder}' has no poses.json: write a list of {{\"image\": FILE, \"q_rad\": [...]}} entries"
        )
    entries = json.loads(path.read_text())
    names, images = load_images(folder)
    by_name = dict(zip(names, images, strict=True))
    missing = [e["image"] for e in entries if e["image"] not in by_name]
    if missing:
        raise CalibrationError(f"poses.json names images not in '{folder}': {missing}")
    return ([e["image"] for e in entries], np.array([e["q_rad"] for e in entries], dtype=float),
            [by_name[e["image"]] for e in entries])


def _extrinsics(args: argparse.Namespace) -> dict[str, Any]:
    desc = resolve_robot(args.robot)
    rgb = tuple(args.marker_rgb)
    offset = np.asarray(args.marker_offset_m, dtype=float)
    truth = None
    if args.sim:
        from calibration.sim_capture import (
            SimCaptureConfig,
            camera_name,
            render_marker_views,
            sample_marker_poses,
            sim_camera_truth,
        )

        scene = _sim_scene(args)
        try:
            cap = SimCaptureConfig(marker_rgb=rgb, marker_offset_m=tuple(offset))
            q = sample_marker_poses(scene, args.n_poses, np.random.default_rng(args.seed), cap)
            images = render_marker_views(scene, q, cap)
            names = [f"sim pose {i}" for i in range(len(q))]
            camera = camera_name(scene)
            _, truth = sim_camera_truth(scene)
        finally:
            scene.close()
    else:
        if not args.images:
            raise CalibrationError("give --images FOLDER (images + poses.json) or --sim")
        names, q, images = _poses_file(Path(args.images))
        camera = None
    if not args.intrinsics:
        raise CalibrationError("give --intrinsics FILE (from `reach-stack calibrate camera`)")
    h, w = images[0].shape[:2]
    intr = load_intrinsics(args.intrinsics, camera=camera, image_size=(w, h))
    flange = flange_poses(desc, q)
    points = (flange @ np.append(offset, 1.0))[:, :3]
    result = estimate_extrinsics(points, _marker_pixels(images, rgb), intr, desc.name,
                                 ExtrinsicsConfig(min_poses=args.min_poses), names)
    extr = result.extrinsics
    report: dict[str, Any] = {
        "camera": extr.camera, "robot": extr.robot, "camera_position_m": extr.camera_position_m.tolist(),
        "rotation": list(extr.rotation), "rms_reprojection_px": result.rms_px, "used": len(result.used),
        "rejected": _rejected(result.rejected),
    }
    if truth is not None:
        dpos, drot = pose_error(extr, truth)
        report["truth_error"] = {"position_m": dpos, "rotation_deg": float(np.degrees(drot))}
    save_result(args.output, extr, report)
    return report


# ---------------------------------------------------------------------------------------- kinematics
def _kinematics(args: argparse.Namespace) -> dict[str, Any]:
    desc = resolve_robot(args.robot)
    truth = None
    if args.sim:
        rng = np.random.default_rng(args.seed)
        truth = np.full(desc.n_joints, args.scale) if len(args.scale) == 1 else np.asarray(args.scale)
        q = sample_joint_configurations(desc, args.n_poses, rng, joints=range(desc.n_joints), margin_rad=0.1)
        observed = ee_positions(scaled(desc, truth), q) + rng.normal(0, args.noise_m, (len(q), 3))
    else:
        if not args.observations:
            raise CalibrationError("give --observations FILE (JSON with q_rad and observed_m lists) or --sim")
        try:
            doc = json.loads(Path(args.observations).read_text())
            q, observed = np.asarray(doc["q_rad"], float), np.asarray(doc["observed_m"], float)
        except (OSError, ValueError, KeyError) as exc:
            raise CalibrationError(
                f"cannot read observations '{args.observations}': {exc} "
                "(expected JSON {\"q_rad\": [[...]], \"observed_m\": [[x, y, z]]})"
            ) from None
    calib = identify_link_scales(desc, q, observed, KinematicConfig(mode=args.mode, min_poses=args.min_poses))
    report: dict[str, Any] = {
        "robot": calib.robot, "mode": calib.mode, "factors": list(calib.factors), "std": list(calib.std),
        "rms_residual_m": calib.rms_residual_m, "n_poses": calib.n_poses,
    }
    if truth is not None:
        est = np.asarray(calib.factors)
        rows = np.asarray(calib.std) > 0
        report["truth_error"] = {"max_rel": float(np.max(np.abs(est[rows] / truth[rows] - 1)))}
    save_result(args.output, calib, report)
    return report


TARGETS: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {
    "camera": _camera,
    "extrinsics": _extrinsics,
    "kinematics": _kinematics,
}


def run(args: argparse.Namespace) -> int:
    """Calibrate `args.target`, write the result file, print the report."""
    if args.target != "kinematics" and not args.sim and not args.images:
        raise CalibrationError(f"calibrate {args.target}: give --images FOLDER or --sim")
    report = TARGETS[args.target](args)
    report["output"] = str(args.output)
    if args.json:
        print(json.dumps(report))
    else:
        for key, value in report.items():
            print(f"{key}: {value}")
    return 0


def _rgb(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"colour components are 0..1, got {text}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `calibrate`."""
    parser = subparsers.add_parser(
        "calibrate", help="calibrate the camera (intrinsics), camera-to-robot pose, or link lengths",
        description="Writes a versioned result file only on success; --sim renders/simulates the data.",
    )
    parser.add_argument("target", choices=sorted(TARGETS), help="what to calibrate")
    parser.add_argument("--images", help="folder of images (extrinsics: with poses.json)")
    parser.add_argument("--sim", action="store_true", help="make the data in the sim instead of reading files")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560)")
    parser.add_argument("--camera", help="camera identity written to the file (default: folder name / sim:ROBOT)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="seed of the sim data")
    parser.add_argument("--width", type=positive_int, default=640, help="sim image width [px]")
    parser.add_argument("--height", type=positive_int, default=480, help="sim image height [px]")
    parser.add_argument("--board", default="7x5", help="chessboard inner corners COLSxROWS (default 7x5)")
    parser.add_argument("--square-m", type=positive_float, default=0.04, help="chessboard square side [m]")
    parser.add_argument("--distortion", default="radial", choices=sorted(DISTORTION_MODELS))
    parser.add_argument("--n-images", type=positive_int, default=20, help="sim chessboard views")
    parser.add_argument("--min-images", type=positive_int, default=IntrinsicsConfig.min_images)
    parser.add_argument("--intrinsics", help="intrinsics file (for extrinsics)")
    parser.add_argument("--n-poses", type=positive_int, default=None,
                        help="sim arm poses (extrinsics 40, kinematics 20)")
    parser.add_argument("--min-poses", type=positive_int, default=None, help="usable poses needed")
    parser.add_argument("--marker-rgb", type=_rgb, nargs=3, default=(0.1, 0.85, 0.2), help="marker ball colour")
    parser.add_argument("--marker-offset-m", type=float, nargs=3, default=(0.0, 0.0, 0.08),
                        help="marker centre in the flange frame [m]")
    parser.add_argument("--observations", help="kinematics: JSON with q_rad (N x n) and observed_m (N x 3)")
    parser.add_argument("--mode", default="per_row", choices=sorted(MODES), help="kinematics: factors to fit")
    parser.add_argument("--scale", type=float, nargs="+", default=[1.1],
                        help="kinematics --sim: true link scale (1 or one per DH row)")
    parser.add_argument("--noise-m", type=nonneg_float, default=0.001, help="kinematics --sim: observation noise [m]")
    parser.add_argument("-o", "--output", help="result file (default: TARGET.json)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.set_defaults(func=_run_with_defaults)


def _run_with_defaults(args: argparse.Namespace) -> int:
    defaults = {"extrinsics": (40, ExtrinsicsConfig.min_poses), "kinematics": (20, KinematicConfig.min_poses),
                "camera": (None, None)}
    n_poses, min_poses = defaults[args.target]
    args.n_poses = args.n_poses if args.n_poses is not None else n_poses
    args.min_poses = args.min_poses if args.min_poses is not None else min_poses
    args.output = args.output or f"{args.target}.json"
    return run(args)
