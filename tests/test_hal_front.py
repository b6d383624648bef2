"""The shared Arm front: config validation, enable checks, driver failures, threads, settle."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from hal.arm import ArmConfig, ArmConfigError, SettleTimeoutError
from hal.camera import Camera
from hal.errors import ArmFaultError, ArmStoppedError, CameraNotFoundError, HalError
from hal.loopback import LoopbackArm
from hal.types import ArmState, ArmStatus, Frame


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"motion": "teleport"}, "valid: smooth, direct"),
        ({"control_rate_hz": 0.0}, "control_rate_hz"),
        ({"max_step_rad": float("nan")}, "max_step_rad"),
        ({"command_timeout_s": -1.0}, "command_timeout_s"),
    ],
)
def test_bad_config_values_are_refused_with_the_field_name(kwargs, match):
    with pytest.raises(ArmConfigError, match=match):
        ArmConfig(**kwargs)


def test_connect_twice_opens_the_driver_once(puma560):
    class Counting(LoopbackArm):
        connects = 0

        def _driver_connect(self) -> None:
            self.connects += 1

    arm = Counting(puma560)
    assert arm.connect().connect() is arm
    assert arm.connects == 1
    arm.close()


def test_concurrent_connects_open_the_driver_once(puma560):
    class SlowCounting(LoopbackArm):
        connects = 0

        def _driver_connect(self) -> None:
            self.connects += 1
            time.sleep(0.05)  # a bus that takes a while to open: the window for a second connect

    arm = SlowCounting(puma560)
    threads = [threading.Thread(target=arm.connect) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert arm.connects == 1 and arm.status is ArmStatus.INACTIVE
    arm.close()


def test_a_camera_that_cannot_open_leaves_the_arm_disconnected_and_the_driver_closed(puma560):
    class Missing(Camera):
        def _open_device(self) -> None:
            raise CameraNotFoundError("cannot open camera 7: unplugged")

        def _close_device(self) -> None:
            pass

        def _read_frame(self) -> Frame:
            raise AssertionError("never read")

    class Tracking(LoopbackArm):
        closed = False

        def _driver_close(self) -> None:
            self.closed = True

    arm = Tracking(puma560, camera=Missing("7"))
    with pytest.raises(CameraNotFoundError, match="unplugged"):
        arm.connect()
    assert arm.status is ArmStatus.DISCONNECTED and arm.closed


def test_enable_refuses_a_measured_pose_far_outside_the_limits(puma560):
    start = puma560.home.copy()
    start[0] = puma560.upper[0] + 0.5
    arm = LoopbackArm(puma560, initial_rad=start)
    arm.connect()
    with pytest.raises(ArmFaultError, match=r"joints \[0\].*move them inside by hand"):
        arm.enable()
    assert arm.status is ArmStatus.INACTIVE
    arm.close()


def test_enable_starts_from_a_pose_just_outside_a_limit_clipped_inside(puma560, caplog):
    start = puma560.home.copy()
    start[0] = puma560.upper[0] + 1e-4
    arm = LoopbackArm(puma560, initial_rad=start)
    arm.connect()
    with caplog.at_level(logging.WARNING, logger="hal.arm"):
        arm.enable()
    assert arm.goal_rad[0] == puma560.upper[0]
    assert "slightly outside the limits" in caplog.text
    arm.close()


def test_a_driver_write_failure_faults_the_arm_and_re_raises(puma560):
    class Broken(LoopbackArm):
        def _driver_write(self, positions_rad, velocities_rad_s) -> None:
            raise OSError("bus off")

    with Broken(puma560) as arm:
        with pytest.raises(OSError, match="bus off"):
            arm.control_step()
        assert arm.status is ArmStatus.FAULT and "bus off" in arm.fault_reason
        with pytest.raises(ArmFaultError, match="bus off"):
            arm.send_joint_delta(np.zeros(6))


def test_a_fault_during_settle_raises_fault_error(puma560):
    class Faulting(LoopbackArm):
        def _driver_write(self, positions_rad, velocities_rad_s) -> None:
            super()._driver_write(positions_rad, velocities_rad_s)
            if self.writes == 20:
                self.fault("drive reported over-current")

    with Faulting(puma560) as arm:
        arm.send_joint_delta(np.radians([8.0, 0, 0, 0, 0, 0]))
        with pytest.raises(ArmFaultError, match="over-current"):
            arm.settle()


def test_settle_times_out_when_the_drive_stops_short(puma560):
    class Short(LoopbackArm):
        """Follows, but stops 5 mrad short of every setpoint: outside the settle tolerance, inside the
        motion monitor's following window."""

        def _driver_read(self) -> ArmState:
            state = super()._driver_read()
            short = state.positions_rad - np.sign(state.positions_rad - self.description.home) * 5e-3
            return ArmState(short, state.velocities_rad_s, state.timestamp_s)

    with Short(puma560) as arm:
        arm.send_joint_delta(np.radians([5.0, 0, 0, 0, 0, 0]))
        with pytest.raises(SettleTimeoutError, match="did not settle within 0.5 s"):
            arm.settle(timeout_s=0.5)
        assert arm.writes == int(0.5 * arm.config.control_rate_hz) + 1
        assert arm.status is ArmStatus.ACTIVE


def test_a_drive_that_does_not_follow_faults_on_the_following_error(puma560):
    class Frozen(LoopbackArm):
        def _driver_read(self) -> ArmState:
            return ArmState(self.description.home.copy(), np.zeros(6), 0.0)

    with Frozen(puma560) as arm:
        arm.send_joint_delta(np.radians([5.0, 0, 0, 0, 0, 0]))
        with pytest.raises(ArmFaultError, match="following error on joint 'joint1'"):
            arm.settle(timeout_s=0.5)
        assert arm.status is ArmStatus.FAULT
        # faulted as soon as the setpoints got one window ahead, long before the 5-degree move was done
        assert arm.writes < 0.5 * arm.config.control_rate_hz / 2


def test_stop_while_inactive_still_latches(puma560):
    arm = LoopbackArm(puma560)
    arm.connect()
    arm.stop("e-stop pressed")
    with pytest.raises(ArmStoppedError, match="e-stop pressed"):
        arm.enable()
    arm.reset_fault()
    arm.enable()
    assert arm.status is ArmStatus.ACTIVE
    arm.close()


def test_stop_in_direct_mode_holds_the_measured_pose(puma560):
    with LoopbackArm(puma560, ArmConfig(motion="direct")) as arm:
        arm.send_joint_delta(np.radians([5.0, 0, 0, 0, 0, 0]))
        held = arm.read_state().positions_rad
        arm.stop()
        for _ in range(5):
            arm.control_step()
        np.testing.assert_array_equal(arm.read_state().positions_rad, held)
        assert arm.status is ArmStatus.FAULT


def test_last_clamp_describes_only_the_latest_command(puma560):
    with LoopbackArm(puma560) as arm:
        arm.send_joint_delta(np.full(6, 1.0))
        assert arm.last_clamp is not None
        assert "step cap on joints [0, 1, 2, 3, 4, 5]" in arm.last_clamp.describe()
        arm.send_joint_delta(np.zeros(6))
        assert arm.last_clamp is None


def test_disconnected_arm_ignores_stop_and_fault(puma560):
    arm = LoopbackArm(puma560)
    arm.stop()
    arm.fault("late bus error")
    assert arm.status is ArmStatus.DISCONNECTED


def test_commands_from_one_thread_while_another_runs_the_control_loop(puma560):
    """The CAN backend's shape: control_step() in its own thread, commands from the caller."""
    arm = LoopbackArm(puma560)
    written: list[np.ndarray] = []
    original = arm._driver_write

    def recording(positions_rad, velocities_rad_s) -> None:
        written.append(np.array(velocities_rad_s))
        original(positions_rad, velocities_rad_s)

    arm._driver_write = recording
    errors: list[BaseException] = []
    done = threading.Event()

    def loop() -> None:
        try:
            while not done.is_set():
                arm.control_step()
        except BaseException as exc:  # surfaced by the assertion below
            errors.append(exc)

    rng = np.random.default_rng(3)
    with arm:
        thread = threading.Thread(target=loop)
        thread.start()
        try:
            for _ in range(300):
                arm.send_joint_delta(rng.uniform(-0.02, 0.02, size=6))
                arm.read_state()
        finally:
            done.set()
            thread.join()
        assert not errors, errors
        assert arm.status is ArmStatus.ACTIVE
        v = np.array(written)
        assert np.all(np.abs(v) <= puma560.max_velocity * (1 + 1e-6))
        # the streamed velocity never jumps by more than max acceleration x dt, even while re-planning
        dv = np.abs(np.diff(v, axis=0)) / arm.config.dt_s
        assert np.all(dv <= puma560.max_acceleration * (1 + 1e-6) + 1e-9)
        state = arm.settle(timeout_s=10.0)
        np.testing.assert_allclose(state.positions_rad, arm.goal_rad, atol=arm.config.settle_tolerance_rad)


def test_hal_errors_share_one_family():
    assert issubclass(ArmConfigError, HalError) and issubclass(SettleTimeoutError, HalError)
