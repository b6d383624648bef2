"""Target localisation in the sim (detection, back-projection, triangulation) and the Kalman tracker."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.localisation import (
    BackProjectionConfig,
    BlobDetectorConfig,
    TargetLocaliser,
    TargetTracker,
    TrackerConfig,
    TrackStatus,
    detect_blob,
    detection_error_std_m,
    triangulate,
)
from calibration.sim_capture import calibration_scene_config, sim_camera_truth
from hal.sim.scene import SimScene
from reach_stack.scene_objects import TargetBodies, TargetLooks
from reach_stack.targets import TargetConfig, random_target
from robots.catalogue import get_robot

# Stated accuracies at 640x480, camera ~2.2 m away: ray-plane within 1 cm, two-view triangulation
# within 1 cm. Depth from the ball's apparent size (radius ~20 px) is coarse: median error within 5 cm
# (a ball partly hidden by the arm looks smaller and is placed too far: up to ~15 cm measured).
# The 5 cm ball these tolerances were measured with, without shadow or tool marker.
BALL = TargetLooks(radius_m=0.05, shadow_rgba=None, marker_rgba=None)
PLANE_TOL_M = 0.01
TWO_VIEW_TOL_M = 0.01
SPHERE_MEDIAN_TOL_M = 0.05


@pytest.fixture(scope="module")
def scene():
    sc = SimScene(get_robot("puma560"), calibration_scene_config(640, 480))
    yield sc
    sc.close()


@pytest.fixture(scope="module")
def ball(scene):
    return TargetBodies(scene, BALL)


def _targets(n: int, seed: int) -> np.ndarray:
    desc = get_robot("puma560")
    rng = np.random.default_rng(seed)
    return np.stack([random_target(desc, TargetConfig(), rng) for _ in range(n)])


def _detector(scene: SimScene) -> BlobDetectorConfig:
    return BlobDetectorConfig(rgb=BALL.rgba[:3])


def test_plane_and_sphere_backprojection_accuracy(scene, ball):
    intr, extr = sim_camera_truth(scene)
    errors = {"plane": [], "sphere": []}
    missed = 0
    for target in _targets(8, 11):
        ball.place(target[None])
        image = scene.render()
        for method in errors:
            known = BackProjectionConfig(plane_point_m=(0.0, 0.0, float(target[2])),
                                         sphere_radius_m=BALL.radius_m)
            found = TargetLocaliser(intr, extr, method, _detector(scene), known).locate(image)
            if found is None:  # the arm hides part of the ball: refused rather than mislocated
                missed += 1
                continue
            errors[method].append(np.linalg.norm(found.position_m - target))
    assert missed <= 2 * 2
    assert max(errors["plane"]) < PLANE_TOL_M
    assert np.median(errors["sphere"]) < SPHERE_MEDIAN_TOL_M


def test_two_view_triangulation_accuracy(scene, ball):
    intr, extr_a = sim_camera_truth(scene)
    cam_a = scene.camera
    cam_b = replace(cam_a, eye_m=(cam_a.eye_m[0], -cam_a.eye_m[1], cam_a.eye_m[2]))
    located = 0
    for target in _targets(6, 12):
        ball.place(target[None])
        scene.set_camera(cam_a)
        blob_a = detect_blob(scene.render(), _detector(scene))
        scene.set_camera(cam_b)
        _, extr_b = sim_camera_truth(scene)
        blob_b = detect_blob(scene.render(), _detector(scene))
        if blob_a is None or blob_b is None:
            continue
        located += 1
        px_a, px_b = blob_a.centre_px, blob_b.centre_px
        point = triangulate([px_a, px_b], [(intr, extr_a), (intr, extr_b)])
        assert np.linalg.norm(point - target) < TWO_VIEW_TOL_M
    scene.set_camera(cam_a)
    assert located >= 4


def test_hidden_target_is_not_detected_and_wrong_size_image_refused(scene, ball):
    intr, extr = sim_camera_truth(scene)
    ball.place(np.array([[0.0, 0.0, -2.0]]))  # under the floor
    localiser = TargetLocaliser(intr, extr, "plane", _detector(scene))
    assert localiser.locate(scene.render()) is None
    with pytest.raises(CalibrationError, match="calibrated at 640x480"):
        localiser.locate(scene.render(320, 240))


def test_tracker_on_sim_detections_with_misses_and_an_outlier(scene, ball):
    intr, extr = sim_camera_truth(scene)
    target = _targets(1, 13)[0]
    known = BackProjectionConfig(plane_point_m=(0.0, 0.0, float(target[2])))
    localiser = TargetLocaliser(intr, extr, "plane", _detector(scene), known)
    # measurement noise from the measured detection error over a few placements
    est, truths = [], []
    for t in _targets(8, 14):
        ball.place(t[None])
        cfg = replace(known, plane_point_m=(0.0, 0.0, float(t[2])))
        found = TargetLocaliser(intr, extr, "plane", _detector(scene), cfg).locate(scene.render())
        if found is not None:
            est.append(found.position_m)
            truths.append(t)
    assert len(est) >= 4
    std = max(detection_error_std_m(np.array(est), np.array(truths)), 1e-3)
    tracker = TargetTracker(TrackerConfig(measurement_std_m=std, lost_after_misses=4))
    ball.place(target[None])
    frame = scene.render()
    measurement = localiser.locate(frame).position_m
    states = [tracker.update(measurement) for _ in range(5)]
    assert states[-1].status is TrackStatus.TRACKING
    # two missed detections: the track coasts and keeps its estimate
    for _ in range(2):
        st = tracker.update(None)
        assert st.status is TrackStatus.COASTING and np.linalg.norm(st.position_m - target) < PLANE_TOL_M
    # an outlier half a metre off is gated out
    st = tracker.update(measurement + np.array([0.5, 0.0, 0.0]))
    assert st.outlier and st.status is TrackStatus.COASTING
    assert np.linalg.norm(st.position_m - target) < PLANE_TOL_M
    # a good detection resumes tracking
    st = tracker.update(localiser.locate(frame).position_m)
    assert st.status is TrackStatus.TRACKING and st.misses == 0


def test_tracker_follows_a_moving_target_and_goes_lost_after_n_misses():
    rng = np.random.default_rng(15)
    cfg = TrackerConfig(dt_s=0.1, measurement_std_m=0.005, lost_after_misses=3)
    tracker = TargetTracker(cfg)
    velocity = np.array([0.05, -0.02, 0.0])
    errors, raw, velocities = [], [], []
    for k in range(60):
        truth = np.array([0.5, 0.1, 0.6]) + velocity * k * cfg.dt_s
        z = None if k % 7 == 3 else truth + rng.normal(0, cfg.measurement_std_m, 3)
        if k == 30:
            z = truth + np.array([0.0, 0.4, 0.0])
        st = tracker.update(z)
        if k >= 10 and z is not None and k != 30:
            errors.append(np.linalg.norm(st.position_m - truth))
            raw.append(np.linalg.norm(z - truth))
        if k == 30:
            assert st.outlier
        if k >= 20:
            velocities.append(st.velocity_m_s)
    assert np.mean(errors) < 0.9 * np.mean(raw)  # the filter beats the raw detections
    assert np.linalg.norm(np.mean(velocities, axis=0) - velocity) < 0.01  # unbiased velocity estimate
    assert tracker.update(truth + velocity * cfg.dt_s).status is TrackStatus.TRACKING
    statuses = [tracker.update(None).status for _ in range(3)]
    assert statuses == [TrackStatus.COASTING, TrackStatus.COASTING, TrackStatus.LOST]
    assert tracker.position_m is None
    assert tracker.update([0.1, 0.2, 0.3]).status is TrackStatus.TRACKING  # re-acquired


def test_tracker_rejects_bad_settings_and_measurements():
    with pytest.raises(CalibrationError, match="lost_after_misses"):
        TrackerConfig(lost_after_misses=0)
    with pytest.raises(CalibrationError, match="3 finite numbers"):
        TargetTracker().update([0.0, np.nan, 1.0])
