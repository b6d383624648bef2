"""Camera intrinsics from sim-rendered chessboard views: recovery tolerances and bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calibration.errors import BoardNotFoundError, InsufficientDataError
from calibration.intrinsics import ChessboardSpec, IntrinsicsConfig, calibrate_intrinsics
from calibration.sim_capture import (
    SimCaptureConfig,
    calibration_scene_config,
    camera_name,
    render_chessboard_views,
    sim_camera_truth,
)
from hal.sim.scene import SimScene
from robots.catalogue import get_robot

# Stated tolerances (640x480 sim camera, 20 views): focal length within 1 %, principal point within 2 px.
FOCAL_TOL_REL = 0.01
PRINCIPAL_TOL_PX = 2.0


@pytest.fixture(scope="module")
def scene():
    sc = SimScene(get_robot("puma560"), calibration_scene_config(640, 480))
    yield sc
    sc.close()


@pytest.mark.parametrize("seed", [101, 202])  # not the seeds used while developing (1..5)
def test_intrinsics_recovered_within_tolerance(scene, seed):
    images = render_chessboard_views(scene, 20, np.random.default_rng(seed))
    truth, _ = sim_camera_truth(scene)
    result = calibrate_intrinsics(images, SimCaptureConfig().board, camera_name(scene))
    got = result.intrinsics
    assert len(result.used) >= 15
    assert abs(got.fx_px / truth.fx_px - 1) < FOCAL_TOL_REL
    assert abs(got.fy_px / truth.fy_px - 1) < FOCAL_TOL_REL
    assert abs(got.cx_px - truth.cx_px) < PRINCIPAL_TOL_PX
    assert abs(got.cy_px - truth.cy_px) < PRINCIPAL_TOL_PX
    assert got.image_size == (640, 480) and got.camera == "sim:puma560"
    assert result.rms_px < 1.0


def test_too_few_views_names_usable_count_and_rejections(scene):
    images = render_chessboard_views(scene, 4, np.random.default_rng(7))
    blank = np.full_like(images[0], 128)
    with pytest.raises(InsufficientDataError, match=r"only 4 of 5 images usable, 8 needed.*blank: 7x5 board not found"):
        calibrate_intrinsics(images + [blank], SimCaptureConfig().board, "cam",
                             names=[f"v{i}" for i in range(4)] + ["blank"])


def test_board_never_found_is_a_clear_error(scene):
    images = render_chessboard_views(scene, 3, np.random.default_rng(8))
    wrong = ChessboardSpec(9, 6, 0.04)
    with pytest.raises(BoardNotFoundError, match="9x6 inner-corner board was found in none of the 3 images"):
        calibrate_intrinsics(images, wrong, "cam")


def test_duplicate_and_wrong_size_views_are_rejected_with_reasons(scene):
    images = render_chessboard_views(scene, 10, np.random.default_rng(9))
    small = images[0][::2, ::2].copy()
    result = calibrate_intrinsics(images + [images[3].copy(), small], SimCaptureConfig().board, "cam",
                                  IntrinsicsConfig(max_focal_std_ratio=0.05))
    reasons = {r.name: r.reason for r in result.rejected}
    assert "near-duplicate of image 3" in reasons["image 10"]
    assert "image size 320x240 differs" in reasons["image 11"]


def test_fronto_parallel_views_are_refused_as_degenerate(scene):
    flat = replace(SimCaptureConfig(), board_tilt_deg=0.0, board_roll_deg=20.0, board_distance_m=(0.6, 0.6))
    images = render_chessboard_views(scene, 10, np.random.default_rng(10), flat)
    with pytest.raises(InsufficientDataError, match="views too alike: only 0 of 10 usable views show the board tilted"):
        calibrate_intrinsics(images, flat.board, "cam")
