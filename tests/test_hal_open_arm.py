"""`hal.open_arm(description, ArmSpec)`: one factory for every backend; a bad spec is refused before anything opens."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from hal.errors import ArmSpecError
from hal.open_arm import ArmSpec, open_arm
from hal.types import ArmStatus

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("spec", "message"), [
    ({"backend": "serial"}, "unknown backend 'serial'; choose one of: can, sim"),
    ({"backend": "can", "mock": True, "codec": "nonesuch"}, "unknown CAN codec 'nonesuch'"),
    ({"backend": "can", "interface": "vcan_typo"}, "unknown python-can interface 'vcan_typo'"),
    ({"backend": "sim", "mock": True}, "drop mock, or use backend 'can'"),
    ({"backend": "can", "link_scale": 1.1}, "a real arm has its own"),
    ({"backend": "sim", "link_scale": 0.0}, "link_scale must be a positive number"),
    ({"backend": "can", "mock": True, "motion": "direct"}, "exists in simulation only"),
    ({"backend": "sim", "motion": "warp"}, "unknown motion 'warp'"),
    ({"backend": "sim", "feedback_timeout_s": -1.0}, "feedback_timeout_s must be positive"),
])
def test_a_spec_naming_what_does_not_exist_is_refused_with_what_to_do(spec, message) -> None:
    with pytest.raises(ArmSpecError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ArmSpec(**spec)


@pytest.mark.parametrize(("spec", "message"), [
    ({"backend": "can", "interface": "virtual", "camera": "0"}, "needs its calibration file: pass --joint-map"),
    ({"backend": "can", "interface": "virtual", "joint_map": "map.json"}, "needs a camera: pass --camera"),
])
def test_a_real_can_arm_without_its_files_is_refused_before_a_bus_opens(puma560, spec, message) -> None:
    with pytest.raises(ArmSpecError, match=message):
        open_arm(puma560, ArmSpec(**spec))


def test_the_sim_backend_comes_with_its_plant_and_teleports(puma560) -> None:
    opened = open_arm(puma560, ArmSpec(backend="sim", motion="direct"))
    try:
        assert opened.arm.status is ArmStatus.INACTIVE  # connected; enable() before commands
        assert opened.plant is not None and opened.plant_pose is None
        opened.arm.enable()
        pose = puma560.home + 0.2
        opened.teleport(pose)
        assert np.allclose(opened.arm.read_state().positions_rad, pose, atol=1e-6)
    finally:
        opened.close()
    assert opened.arm.status is ArmStatus.DISCONNECTED


def test_a_mock_can_arm_gives_its_plant_and_the_motors_pose_to_pose_it_with(puma560) -> None:
    opened = open_arm(puma560, ArmSpec(backend="can", mock=True, link_scale=1.1))
    try:
        assert opened.teleport is None and opened.plant_pose is not None  # a CAN arm moves, it does not teleport
        opened.arm.enable()
        opened.arm.send_joint_delta(np.r_[0.05, np.zeros(puma560.n_joints - 1)])
        opened.arm.settle(timeout_s=10.0)
        assert opened.plant is not None  # posed from plant_pose by the task layer's PlantWorld
        assert abs(opened.plant_pose()[0] - (puma560.home[0] + 0.05)) < 0.01
    finally:
        opened.close()


def test_the_application_names_no_backend_class() -> None:
    """reach_stack opens arms through hal.open_arm; only the benchmarks of a backend and the mock-arm server,
    which are about that backend, may name one."""
    allowed = {"reach_stack/benchmarks/can.py", "reach_stack/benchmarks/adversarial.py",
               "reach_stack/commands/mock_arm.py"}
    backend_classes = {"SimArm", "CanArm", "MockCanArm", "OpenCVCamera"}
    offenders = []
    for path in sorted((REPO / "reach_stack").rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        if rel in allowed:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and any(a.name in backend_classes for a in node.names):
                offenders.append(f"{rel}:{node.lineno}")
    assert offenders == []


def test_a_plant_camera_offset_moves_the_camera_from_the_setups_pose_and_nothing_else(puma560) -> None:
    from hal.open_arm import spec_plant
    from hal.sim.scene import default_camera_pose

    eye, look = (np.asarray(p) for p in default_camera_pose(puma560))
    moved = spec_plant(puma560, ArmSpec(camera_shift_m=(0.02, 0.0, -0.01), camera_turn_deg=(2.0, 0.0)))
    assert np.allclose(moved.camera.eye_m, eye + [0.02, 0.0, -0.01])
    view, new_view = look - eye, np.asarray(moved.camera.look_at_m) - moved.camera.eye_m
    azimuth = np.degrees(np.arctan2(new_view[1], new_view[0]) - np.arctan2(view[1], view[0]))
    assert azimuth == pytest.approx(2.0, abs=1e-6)  # yaw about the world z axis: the view's heading turns 2 deg
    assert new_view[2] / np.linalg.norm(new_view) == pytest.approx(view[2] / np.linalg.norm(view))  # no pitch
    assert moved.dh == puma560.dh  # the links stay the model's
    assert spec_plant(puma560, ArmSpec()) is puma560


@pytest.mark.parametrize("spec, message", [
    ({"camera_turn_deg": (20.0, 0.0)}, r"camera_turn_deg must be 2 finite numbers within \+-15"),
    ({"camera_shift_m": (0.0, float("nan"), 0.0)}, "camera_shift_m must be 3 finite numbers"),
    ({"camera_shift_m": (0.1, 0.0)}, "camera_shift_m must be 3 finite numbers"),
    ({"backend": "can", "camera_shift_m": (0.01, 0.0, 0.0)}, "a real arm's camera is where it is"),
])
def test_a_plant_camera_offset_that_is_too_large_or_on_a_real_arm_is_refused(spec, message) -> None:
    with pytest.raises(ArmSpecError, match=message):
        ArmSpec(**spec)
