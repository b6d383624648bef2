"""The target from the camera: the outline fit, the calibration folder's checks, the gate, deploy on the mock rig."""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.errors import CalibrationFileError
from calibration.extrinsics import CameraExtrinsics
from calibration.files import save_result
from calibration.kinematic import identify_link_scales
from calibration.localisation import BlobDetectorConfig, detect_blob
from calibration.sim_capture import TINY_RENDERER_SPHERE_SILHOUETTE, camera_name
from hal.loopback import LoopbackArm
from hal.open_arm import ArmSpec
from hal.sim.scene import SimScene
from policies.command import Command
from reach_stack.benchmarks.localisation import truth_calibration
from reach_stack.camera_target import (
    CalibrationMismatchError,
    CameraTargetConfig,
    CameraTargetSpec,
    CameraTargetWorld,
    TargetGate,
    TargetStatus,
    check_target_visible,
    load_camera_calibration,
    open_camera_target,
    target_detector,
)
from reach_stack.cli import main
from reach_stack.deploy import open_backend
from reach_stack.errors import ReachError
from reach_stack.scene_objects import TargetBodies, rig_looks
from reach_stack.targets import TargetConfig, fixed_target, random_target
from reach_stack.world import Distance, EePosition
from robots.catalogue import get_robot
from robots.description import scaled
from robots.kinematics import Kinematics
from robots.workspace import ee_positions, sample_joint_configurations

ORACLE_PUMA = str(Path(__file__).parent / "policies" / "puma560-oracle.pt")  # tests/policies/README.md

PUMA = get_robot("puma560")
LOOKS = rig_looks("classic-v1")


def _write(folder, calibration) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    save_result(folder / "intrinsics.json", calibration.intrinsics)
    save_result(folder / "extrinsics.json", calibration.extrinsics)


@pytest.fixture(scope="module")
def truth():
    return truth_calibration(PUMA)


@pytest.fixture(scope="module")
def cal_dir(tmp_path_factory, truth):
    folder = tmp_path_factory.mktemp("calibration")
    _write(folder, truth)
    return folder


@pytest.fixture(scope="module")
def plant():
    """The mock plant's scene (the policy's 84x84 camera) with the classic rig's bodies."""
    scene = SimScene(PUMA)
    bodies = TargetBodies(scene, LOOKS)
    yield scene, bodies
    scene.close()


def _visible_targets(n: int, seed: int, far_from_tool_m: float = 0.0, seen: bool = True) -> list[np.ndarray]:
    """Random workspace targets the camera sees from home (the arm hides some), farther than `far_from_tool_m`
    from the tool at home; with `seen=False` targets it does not see."""
    scene = SimScene(PUMA)
    bodies = TargetBodies(scene, LOOKS)
    tool = Kinematics(PUMA).fk_position(PUMA.home)
    rng = np.random.default_rng(seed)
    found: list[np.ndarray] = []
    try:
        while len(found) < n:
            target = random_target(PUMA, TargetConfig(), rng)
            bodies.place(target[None])
            blob = detect_blob(scene.render(640, 480), target_detector(LOOKS))
            if (blob is not None) == seen and np.linalg.norm(target - tool) > far_from_tool_m:
                found.append(target)
    finally:
        scene.close()
    return found


# ---------------------------------------------------------------------------------------- localisation
def test_the_outline_fit_locates_rendered_targets_within_a_centimetre(plant, cal_dir):
    from reach_stack.camera_target import target_localiser

    scene, bodies = plant
    calibration = load_camera_calibration(cal_dir, PUMA, camera_name(scene))
    localiser = target_localiser(calibration, LOOKS, TINY_RENDERER_SPHERE_SILHOUETTE)
    errors = []
    for target in _visible_targets(8, seed=31337):
        bodies.place(target[None])
        located = localiser.locate(scene.render(640, 480))
        assert located is not None
        errors.append(np.linalg.norm(located.position_m - target))
    assert np.median(errors) < 0.01
    assert max(errors) < 0.02


def test_a_partly_hidden_ball_is_not_a_measurement():
    image = np.full((240, 320, 3), 110, np.uint8)
    cv2.circle(image, (160, 120), 30, (255, 242, 51), thickness=-1)
    strict = BlobDetectorConfig(max_outline_deviation=0.1)
    whole = detect_blob(image, strict)
    assert whole is not None and whole.ellipse is not None
    assert np.allclose(whole.ellipse.semi_axes_px, 30.0, atol=0.7)
    assert np.allclose(whole.ellipse.centre_px, (160.0, 120.0), atol=0.1)
    image[:, 178:] = 110  # an occluder takes a 12 px slice off the ball's side: the fill-ratio test lets it pass
    assert detect_blob(image, BlobDetectorConfig()) is not None
    assert detect_blob(image, strict) is None


# ---------------------------------------------------------------------------------------- bad input
def test_calibration_for_another_camera_or_robot_is_refused_naming_both(tmp_path, truth):
    other_robot = tmp_path / "robot"
    _write(other_robot, replace(truth, extrinsics=replace(truth.extrinsics, robot="rv6sl")))
    with pytest.raises(CalibrationFileError, match="rv6sl") as err:
        load_camera_calibration(other_robot, PUMA, "sim:puma560")
    assert "puma560" in str(err.value)

    other_camera = tmp_path / "camera"
    _write(other_camera, truth)
    with pytest.raises(CalibrationFileError, match="sim:puma560") as err:
        load_camera_calibration(other_camera, PUMA, "sim:puma560 links x1.1")
    assert "links x1.1" in str(err.value)

    small = tmp_path / "small"
    _write(small, replace(truth, intrinsics=replace(truth.intrinsics, width_px=320, height_px=240)))
    with pytest.raises(CalibrationFileError, match="640x480"):
        load_camera_calibration(small, PUMA, "sim:puma560")
    with pytest.raises(CalibrationFileError, match="calibrate camera"):
        load_camera_calibration(tmp_path / "missing", PUMA, "sim:puma560")


def test_a_scaled_mock_arm_keeps_the_nominal_camera_and_its_calibration(tmp_path, truth):
    """The x1.1 mock arm is seen by the nominal arm's camera: the nominal's intrinsics and extrinsics, with the
    kinematics of its links, pass the calibration check; a training scene of that arm frames the camera from
    its longer reach, another camera."""
    folder = tmp_path / "x1.1"
    _write(folder, truth)
    q = sample_joint_configurations(PUMA, 20, np.random.default_rng(3), joints=range(PUMA.n_joints))
    save_result(folder / "kinematics.json", identify_link_scales(PUMA, q, ee_positions(scaled(PUMA, 1.1), q)))
    opened, world = open_backend(PUMA, ArmSpec(backend="can", mock=True, link_scale=1.1))
    trained = SimScene(scaled(PUMA, 1.1))
    try:
        assert camera_name(opened.plant) == "sim:puma560"
        target_world = open_camera_target(opened, world, CameraTargetSpec(folder), "classic-v1")
        assert target_world.calibration.kinematic
        check = target_world.calibration_check
        assert check is not None and check.residual_px is not None
        assert check.residual_px < CameraTargetConfig().max_reprojection_px
        assert camera_name(trained) == "sim:puma560 links x1.1"
    finally:
        opened.close()
        trained.close()


def test_a_target_the_camera_cannot_see_is_refused(truth):
    with pytest.raises(ReachError, match="behind the camera"):
        check_target_visible(truth, truth.extrinsics.camera_position_m - 0.5 * truth.extrinsics.R[2], 0.08)
    beside = truth.extrinsics.camera_position_m + 1.0 * truth.extrinsics.R[2] + 2.0 * truth.extrinsics.R[0]
    with pytest.raises(ReachError, match="cannot see"):
        check_target_visible(truth, beside, 0.08)
    check_target_visible(truth, _visible_targets(1, seed=4242)[0], 0.08)  # in view: no error


def test_a_moved_camera_is_refused_before_the_arm_is_enabled(tmp_path, truth):
    ext = truth.extrinsics
    moved = CameraExtrinsics.from_matrix(ext.camera, ext.robot, ext.R, ext.t + np.array([0.05, 0.0, 0.0]))
    folder = tmp_path / "moved"
    _write(folder, replace(truth, extrinsics=moved))
    opened, world = open_backend(PUMA, ArmSpec(backend="can", mock=True))
    try:
        before = opened.arm.read_state().positions_rad
        with pytest.raises(CalibrationMismatchError, match="no longer matches"):
            open_camera_target(opened, world, CameraTargetSpec(folder), "classic-v1")
        assert opened.arm.status.value != "active"
        assert np.allclose(opened.arm.read_state().positions_rad, before, atol=1e-6)
        _write(tmp_path / "good", truth)
        good = open_camera_target(opened, world, CameraTargetSpec(tmp_path / "good"), "classic-v1")
        assert good.calibration_check.residual_px < good.config.max_reprojection_px
    finally:
        opened.close()


# ---------------------------------------------------------------------------------------- the gate
class _DrawingWorld:
    """A world that draws the target into `scene` and knows nothing else (the gate's test double)."""

    def __init__(self, bodies: TargetBodies) -> None:
        self.bodies = bodies

    def place_target(self, target_m: np.ndarray) -> None:
        self.bodies.place(np.asarray(target_m)[None])

    def target_estimate(self) -> np.ndarray:
        return self.bodies.positions_m[0]

    def ee_position(self) -> EePosition:
        return EePosition(np.zeros(3), truth=True)

    def distance(self) -> Distance:
        return Distance(1.0, truth=True)

    def true_ee_position(self) -> np.ndarray:
        return np.zeros(3)

    def true_distance_m(self) -> float:
        return 1.0

    def reset_pose(self, home_rad: np.ndarray) -> None:
        pass

    def record(self, width_px: int, height_px: int) -> np.ndarray:
        return self.bodies._scene.render(width_px, height_px)


class _Recording:
    """A commander that records the target it is given and moves nothing."""

    def __init__(self) -> None:
        self.targets: list[np.ndarray] = []

    def command(self, seen, arm, target_m):
        self.targets.append(np.asarray(target_m).copy())
        return Command.act(0)

    def reset(self) -> None:
        pass


def test_the_gate_hands_the_decider_the_estimate_and_holds_while_the_target_is_lost(plant, truth):
    scene, bodies = plant
    inner = _DrawingWorld(bodies)
    arm = LoopbackArm(PUMA)
    arm.connect()
    config = CameraTargetConfig(apparent_radius_factor=TINY_RENDERER_SPHERE_SILHOUETTE)
    world = CameraTargetWorld(inner, arm, lambda: scene.render(640, 480), truth, LOOKS, drawn=True, config=config)
    decider = _Recording()
    gate = TargetGate(decider, world)
    target = _visible_targets(1, seed=2718, far_from_tool_m=0.4)[0]
    world.place_target(target)
    world.reset_pose(PUMA.home)
    command = gate.command(None, arm, inner.target_estimate())  # what deploy's rollout hands it: the world's target
    assert command.kind.value == "action"
    given = decider.targets[-1]
    assert np.allclose(given, world.target_estimate())
    assert 0 < np.linalg.norm(given - target) < 0.01  # the estimate, not the placed target

    bodies.place(np.array([[0.0, 0.0, -5.0]]))  # the target taken away (under the floor)
    held = [gate.command(None, arm, target) for _ in range(world.config.tracker.lost_after_misses)]
    assert held[-1].holds and "target lost" in held[-1].reason
    assert len(decider.targets) == 1 + sum(not c.holds for c in held)
    assert np.all(np.isnan(world.target_estimate()))
    record = world.episodes[-1]
    assert record.count(TargetStatus.LOST) >= 1 and "not seen" in record.lost_reason
    assert record.error_m is not None and record.error_m < 0.01  # the last estimate before the loss


# ---------------------------------------------------------------------------------------- deploy, end to end
def _deploy(argv: list[str]) -> tuple[int, dict, str]:
    """`reach-stack deploy ARGV` in this process: its exit code, last JSON line and stderr. The mock's feedback
    watchdog at 2 s (a held arm's ticks render back to back, and on a loaded machine its motor threads may wait
    longer than the default 0.5 s)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["deploy", "--policy", ORACLE_PUMA, "--feedback-timeout", "2", *argv])
    lines = out.getvalue().strip().splitlines()
    return code, json.loads(lines[-1]) if lines else {}, err.getvalue()


def test_deploy_on_the_mock_rig_reaches_the_camera_estimate_and_reports_its_error(cal_dir, tmp_path):
    # a target the camera sees from home, 17.6 cm from the tool, on the 5-degree lattice (+10, +10, +5 deg on the
    # policy joints): the shipped policy reaches its estimate in 5 steps of real control periods on the mock arm
    target = fixed_target(PUMA, TargetConfig(fixed_offset_deg=(10.0, 10.0, 5.0)), None)
    assert np.linalg.norm(target - Kinematics(PUMA).fk_position(PUMA.home)) > 0.15
    code, summary, err = _deploy(["--backend", "can", "--mock", "--calibration", str(cal_dir), "--oracle-stop",
                                  "--fallback", "ik", "--target", *[f"{v:.4f}" for v in target], "--episodes", "1",
                                  "--record", "0", "--out", str(tmp_path), "--json"])
    assert code == 0, err
    assert summary["target_source"] == "camera"
    report = summary["target"]
    assert report["calibration_check"]["reprojection_px"] < 12
    episode = report["episodes"][0]
    assert episode["lost_ticks"] == 0
    assert np.allclose(episode["truth_m"], np.round(target, 4), atol=1e-4)
    assert 0 < episode["error_cm"] < 1.0
    assert report["error_cm_median"] == pytest.approx(episode["error_cm"])
    assert summary["final_distance_cm_mean"] < 3.0  # the reach ends near the real target (oracle or fallback)


def test_deploy_holds_the_arm_when_the_camera_does_not_see_the_target(cal_dir, tmp_path):
    target = _visible_targets(1, seed=1618, seen=False)[0]  # hidden behind the arm at home
    code, summary, err = _deploy(["--backend", "can", "--mock", "--calibration", str(cal_dir), "--oracle-stop",
                                  "--target", *[f"{v:.4f}" for v in target], "--episodes", "1", "--record", "0",
                                  "--out", str(tmp_path), "--json"])
    assert code == 0, err
    episode = summary["target"]["episodes"][0]
    assert episode["lost_ticks"] == episode["ticks"] and episode["estimate_m"] is None
    assert "does not see the target" in episode["lost_reason"]
    assert summary["success_rate"] == 0.0
    home_distance = np.linalg.norm(Kinematics(PUMA).fk_position(PUMA.home) - np.round(target, 4))
    assert summary["final_distance_cm_mean"] == pytest.approx(100 * home_distance, abs=0.05)  # it never moved
