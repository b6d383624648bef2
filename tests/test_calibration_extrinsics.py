"""Camera-to-base extrinsics from a marker on the end effector, in the sim: tolerances and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import InsufficientDataError
from calibration.extrinsics import estimate_extrinsics, pose_error
from calibration.intrinsics import calibrate_intrinsics
from calibration.localisation import BlobDetectorConfig, detect_blob
from calibration.sim_capture import (
    SimCaptureConfig,
    calibration_scene_config,
    camera_name,
    marker_positions_m,
    render_chessboard_views,
    render_marker_views,
    sample_marker_poses,
    sim_camera_truth,
)
from hal.sim.scene import SimScene
from robots.catalogue import get_robot

# Stated tolerances (640x480, camera ~2.2 m from the arm, 40 poses): camera centre within 1 cm and
# orientation within 1 deg, with the intrinsics themselves calibrated from rendered chessboards.
POSITION_TOL_M = 0.01
ROTATION_TOL_RAD = np.radians(1.0)


def _scene(robot: str) -> SimScene:
    return SimScene(get_robot(robot), calibration_scene_config(640, 480))


def _observations(scene: SimScene, n: int, seed: int):
    cap = SimCaptureConfig()
    q = sample_marker_poses(scene, n, np.random.default_rng(seed), cap)
    images = render_marker_views(scene, q, cap)
    px = np.full((n, 2), np.nan)
    for i, image in enumerate(images):
        blob = detect_blob(image, BlobDetectorConfig(rgb=cap.marker_rgb))
        if blob is not None:
            px[i] = blob.centre_px
    return marker_positions_m(scene, q, cap), px


@pytest.mark.parametrize(("robot", "seed"), [("puma560", 303), ("rv6sl", 404)])
def test_extrinsics_recovered_end_to_end(robot, seed):
    scene = _scene(robot)
    try:
        truth_intr, truth_extr = sim_camera_truth(scene)
        intr = calibrate_intrinsics(render_chessboard_views(scene, 16, np.random.default_rng(seed)),
                                    SimCaptureConfig().board, camera_name(scene)).intrinsics
        points, px = _observations(scene, 40, seed)
    finally:
        scene.close()
    result = estimate_extrinsics(points, px, intr, robot)
    dpos, drot = pose_error(result.extrinsics, truth_extr)
    assert dpos < POSITION_TOL_M and drot < ROTATION_TOL_RAD, (dpos, np.degrees(drot))
    assert result.extrinsics.robot == robot and result.extrinsics.camera == f"sim:{robot}"
    assert result.rms_px < 1.0
    # undetected poses are reported, not silently dropped
    missing = int(np.sum(~np.isfinite(px[:, 0])))
    assert sum(r.reason == "marker not detected" for r in result.rejected) == missing
    # with the exact intrinsics the pose is better still
    exact = estimate_extrinsics(points, px, truth_intr, robot)
    assert pose_error(exact.extrinsics, truth_extr)[0] < POSITION_TOL_M / 2


def test_too_few_poses_is_refused_with_counts():
    scene = _scene("puma560")
    try:
        intr, _ = sim_camera_truth(scene)
        points, px = _observations(scene, 6, 5)
    finally:
        scene.close()
    seen = int(np.sum(np.isfinite(px[:, 0])))
    with pytest.raises(InsufficientDataError, match=f"only {seen} of 6 poses usable, 8 needed"):
        estimate_extrinsics(points, px, intr, "puma560")


def test_collinear_marker_positions_are_refused():
    intr = _fake_intrinsics()
    points = np.stack([np.linspace(0.2, 0.8, 12), np.zeros(12), np.full(12, 0.5)], axis=1)
    px = np.column_stack([np.linspace(100, 500, 12), np.full(12, 240.0)])
    with pytest.raises(InsufficientDataError, match="collinear"):
        estimate_extrinsics(points, px, intr, "puma560")


def _fake_intrinsics():
    from calibration.intrinsics import CameraIntrinsics

    return CameraIntrinsics.from_fov("cam", 55.0, 640, 480)
