"""The front's motion monitor and command validation, on the in-memory and pybullet backends."""

from __future__ import annotations

import numpy as np
import pytest

from hal.arm import ArmConfig
from hal.errors import ArmConfigError, ArmFaultError, InvalidCommandError
from hal.loopback import LoopbackArm
from hal.monitor import MonitorConfig
from hal.sim.arm import SimArm
from hal.sim.scene import CameraConfig, SceneConfig
from hal.types import ArmState, ArmStatus


@pytest.mark.parametrize("bad", [
    np.array([1 + 2j, 0, 0, 0, 0, 0]),
    np.array([True, False, False, False, False, False]),
    [0.1, True, 0.0, 0.0, 0.0, 0.0],
    ["0.1"] * 6,
])
def test_complex_boolean_and_string_commands_are_refused_and_the_arm_holds(puma560, bad):
    with LoopbackArm(puma560) as arm:
        goal = arm.goal_rad
        for command in (arm.send_joint_delta, arm.send_joint_positions):
            with pytest.raises(InvalidCommandError, match="real numbers.*booleans, complex numbers and strings"):
                command(bad)
        np.testing.assert_array_equal(arm.goal_rad, goal)
        assert arm.status is ArmStatus.ACTIVE


def test_integer_commands_are_still_taken(puma560):
    with LoopbackArm(puma560) as arm:
        np.testing.assert_array_equal(arm.send_joint_delta(np.zeros(6, dtype=np.int64)), np.zeros(6))


class Drifting(LoopbackArm):
    """Reads `offset` [rad] away from the last setpoint (a drive moved by someone else, a bad encoder)."""

    offset = np.zeros(6)

    def _driver_read(self) -> ArmState:
        state = super()._driver_read()
        return ArmState(state.positions_rad + self.offset, state.velocities_rad_s, state.timestamp_s)


def test_a_measured_pose_beyond_a_limit_faults_and_stops(puma560):
    with Drifting(puma560) as arm:
        q = arm.read_state().positions_rad.copy()
        q[0] = puma560.upper[0]
        arm.send_joint_positions(q)
        arm.settle(timeout_s=10.0)
        arm.offset = np.array([0.025, 0, 0, 0, 0, 0])  # past the 0.02 rad margin, inside the following window
        arm._advance()
        assert arm.status is ArmStatus.FAULT
        assert "joint 'joint1' measures" in arm.fault_reason and "outside its limits" in arm.fault_reason
        with pytest.raises(ArmFaultError):
            arm.send_joint_delta(np.zeros(6))


def test_a_jump_the_velocity_limit_forbids_faults(puma560):
    with Drifting(puma560, ArmConfig(monitor=MonitorConfig(following_window_rad=1.0))) as arm:
        arm.offset = np.array([0, 0.5, 0, 0, 0, 0])  # inside the (wide) following window, but in one period
        arm._advance()
        assert arm.status is ArmStatus.FAULT and "joint 'joint2' jumped 0.5000 rad" in arm.fault_reason


def test_a_pose_just_outside_a_limit_at_enable_may_come_back_but_not_go_further(puma560):
    start = puma560.home.copy()
    start[0] = puma560.upper[0] + 0.1  # within max_step_rad: enable() starts it clipped
    arm = LoopbackArm(puma560, initial_rad=start)
    arm.connect()
    arm._positions = start.copy()
    arm.enable()
    arm.settle(timeout_s=5.0)  # the drive goes to the clipped pose: no fault on the way back
    assert arm.status is ArmStatus.ACTIVE
    arm.close()


def test_monitor_windows_are_validated():
    with pytest.raises(ArmConfigError, match="MonitorConfig.limit_margin_rad"):
        MonitorConfig(limit_margin_rad=-0.1)
    with pytest.raises(ArmConfigError, match="ArmConfig.monitor"):
        ArmConfig(monitor={"limit_margin_rad": 0.1})


@pytest.mark.parametrize("motion", ["direct", "smooth"])
def test_the_sim_backend_moves_across_its_range_without_a_monitor_fault(puma560, motion):
    """Direct motion teleports (training's path): far jumps between goals are setpoints, not faults."""
    rng = np.random.default_rng(0)
    config = SceneConfig(camera=CameraConfig(width_px=32, height_px=32))
    with SimArm(puma560, ArmConfig(motion=motion), config) as arm:
        for _ in range(8 if motion == "direct" else 3):
            arm.send_joint_positions(rng.uniform(puma560.lower, puma560.upper))
            arm.settle(timeout_s=20.0)
            arm._advance()
        assert arm.status is ArmStatus.ACTIVE, arm.fault_reason
