"""The hal.Arm contract: every backend behaves the same through the public API.

Backend-agnostic: only the public API plus the generic hooks `_advance()` (let one control
period pass) and `_driver_write` (wrapped to record the streamed setpoints).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from hal.arm import Arm, ArmConfig
from hal.errors import (
    ArmFaultError,
    ArmNotActiveError,
    ArmStoppedError,
    HalError,
    InvalidCommandError,
    NotConnectedError,
)
from hal.types import ArmStatus

# backends of conftest.BACKENDS that accept ArmConfig(motion="direct"); the others must refuse it
DIRECT_MOTION_BACKENDS = frozenset({"loopback", "sim"})

# Float error only (ruckig integrates exactly).
RTOL = 1e-6
ATOL = 1e-9


def advance(arm: Arm, periods: int) -> None:
    for _ in range(periods):
        arm._advance()


def periods(arm: Arm, seconds: float) -> int:
    return int(np.ceil(seconds * arm.config.control_rate_hz))


def record_setpoints(arm: Arm, monkeypatch: pytest.MonkeyPatch) -> list[tuple[np.ndarray, np.ndarray]]:
    """Wrap the driver's write hook; returns the list it appends (positions, velocities) to."""
    written: list[tuple[np.ndarray, np.ndarray]] = []
    original = arm._driver_write

    def recording(positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        written.append((np.array(positions_rad), np.array(velocities_rad_s)))
        original(positions_rad, velocities_rad_s)

    monkeypatch.setattr(arm, "_driver_write", recording)
    return written


def advance_until_rest(arm: Arm, max_seconds: float) -> None:
    """Let periods pass until the motion ended and the measured velocities are within tolerance (bounded)."""
    for _ in range(periods(arm, max_seconds)):
        slow = np.all(np.abs(arm.read_state().velocities_rad_s) <= arm.config.settle_velocity_rad_s)
        if slow and not arm.is_moving:
            return
        arm._advance()


def nearest_limit(arm: Arm) -> tuple[int, float]:
    """(joint, +1 for its upper / -1 for its lower limit): the limit closest to the current pose."""
    q = arm.read_state().positions_rad
    gaps = np.concatenate([arm.upper_rad - q, q - arm.lower_rad])
    k = int(np.argmin(gaps))
    return (k, 1.0) if k < arm.n_joints else (k - arm.n_joints, -1.0)


# ---------------------------------------------------------------------- lifecycle
def test_a_new_arm_is_disconnected_and_refuses_everything(arm_factory):
    arm = arm_factory()
    assert arm.status is ArmStatus.DISCONNECTED
    with pytest.raises(NotConnectedError, match="connect"):
        arm.read_state()
    with pytest.raises(NotConnectedError):
        arm.send_joint_delta(np.zeros(arm.n_joints))
    with pytest.raises(NotConnectedError):
        arm.enable()


def test_lifecycle_walks_through_its_states(arm_factory):
    arm = arm_factory()
    assert arm.connect() is arm
    assert arm.status is ArmStatus.INACTIVE
    with pytest.raises(ArmNotActiveError, match="enable"):
        arm.send_joint_delta(np.zeros(arm.n_joints))
    arm.enable()
    assert arm.status is ArmStatus.ACTIVE
    arm.disable()
    assert arm.status is ArmStatus.INACTIVE
    with pytest.raises(ArmNotActiveError):
        arm.send_joint_positions(arm.read_state().positions_rad)
    arm.close()
    assert arm.status is ArmStatus.DISCONNECTED


def test_close_is_idempotent_from_every_state(arm_factory):
    for setup in (lambda a: None, Arm.connect, lambda a: (a.connect(), a.enable()), lambda a: a.__enter__().stop()):
        arm = arm_factory()
        setup(arm)
        arm.close()
        arm.close()
        assert arm.status is ArmStatus.DISCONNECTED
        with pytest.raises(NotConnectedError):
            arm.read_state()


def test_context_manager_enables_and_closes_even_on_error(arm_factory):
    arm = arm_factory()
    with pytest.raises(RuntimeError, match="boom"), arm as entered:
        assert entered is arm and arm.status is ArmStatus.ACTIVE
        raise RuntimeError("boom")
    assert arm.status is ArmStatus.DISCONNECTED


def test_read_state_reports_joint_positions_velocities_and_time(arm):
    first = arm.read_state()
    advance(arm, 2)
    second = arm.read_state()
    for state in (first, second):
        assert state.positions_rad.shape == (arm.n_joints,)
        assert state.velocities_rad_s.shape == (arm.n_joints,)
        assert np.all(np.isfinite(state.positions_rad)) and np.all(np.isfinite(state.velocities_rad_s))
        assert np.all(state.positions_rad >= arm.lower_rad) and np.all(state.positions_rad <= arm.upper_rad)
    assert second.timestamp_s >= first.timestamp_s


def test_enable_starts_the_goal_from_the_measured_pose(arm):
    np.testing.assert_allclose(arm.goal_rad, arm.read_state().positions_rad, atol=1e-9)


def test_limits_come_from_the_description(arm):
    np.testing.assert_array_equal(arm.lower_rad, arm.description.lower)
    np.testing.assert_array_equal(arm.upper_rad, arm.description.upper)


# ---------------------------------------------------------------------- commands, limits, clamping
def test_a_small_delta_is_applied_in_full_and_settles_at_the_goal(arm):
    start = arm.read_state().positions_rad
    delta = np.zeros(arm.n_joints)
    delta[:3] = np.radians([5.0, -4.0, 3.0])
    applied = arm.send_joint_delta(delta)
    np.testing.assert_allclose(applied, delta, atol=1e-12)
    assert arm.last_clamp is None
    state = arm.settle(timeout_s=5.0)
    np.testing.assert_allclose(state.positions_rad, start + delta, atol=arm.config.settle_tolerance_rad)
    assert np.all(np.abs(state.velocities_rad_s) <= arm.config.settle_velocity_rad_s)


def test_each_component_is_capped_at_max_step(arm):
    cap = arm.config.max_step_rad
    delta = np.zeros(arm.n_joints)
    delta[0], delta[1] = 3 * cap, -0.5 * cap
    applied = arm.send_joint_delta(delta)
    np.testing.assert_allclose(applied[:2], [cap, -0.5 * cap], atol=1e-12)
    assert arm.last_clamp is not None and arm.last_clamp.step_capped == (0,)


def test_a_goal_past_a_joint_limit_is_clamped_returned_and_logged(arm, caplog):
    joint, side = nearest_limit(arm)
    limit = (arm.upper_rad if side > 0 else arm.lower_rad)[joint]
    margin = 0.25 * arm.config.max_step_rad
    q = arm.read_state().positions_rad.copy()
    q[joint] = limit - side * margin
    arm.send_joint_positions(q)
    arm.settle(timeout_s=10.0)
    delta = np.zeros(arm.n_joints)
    delta[joint] = side * arm.config.max_step_rad
    with caplog.at_level(logging.WARNING):
        applied = arm.send_joint_delta(delta)
    assert applied[joint] == pytest.approx(side * margin, abs=1e-9)
    assert arm.goal_rad[joint] == limit
    assert arm.last_clamp is not None and arm.last_clamp.limit_clamped == (joint,)
    assert "clamped" in caplog.text
    state = arm.settle(timeout_s=5.0)
    assert side * (state.positions_rad[joint] - limit) <= arm.config.settle_tolerance_rad


def test_absolute_positions_are_clamped_to_the_limits(arm):
    q = arm.upper_rad + 1.0
    goal = arm.send_joint_positions(q)
    np.testing.assert_array_equal(goal, arm.upper_rad)
    assert arm.last_clamp is not None and arm.last_clamp.limit_clamped == tuple(range(arm.n_joints))


@pytest.mark.parametrize(
    "bad",
    [[np.nan, 0, 0, 0, 0, 0], [0, np.inf, 0, 0, 0, 0], [0, 0, -np.inf, 0, 0, 0], [0.1] * 5, [0.1] * 7, [[0.1] * 6]],
)
def test_non_finite_or_misshapen_commands_are_refused_and_the_arm_holds(arm, bad):
    arm.send_joint_delta(np.radians([4.0, 0, 0, 0, 0, 0]))
    goal = arm.goal_rad
    with pytest.raises(InvalidCommandError, match="the arm holds"):
        arm.send_joint_delta(np.array(bad, dtype=float))
    with pytest.raises(InvalidCommandError):
        arm.send_joint_positions(np.array(bad, dtype=float))
    np.testing.assert_array_equal(arm.goal_rad, goal)
    assert arm.status is ArmStatus.ACTIVE
    state = arm.settle(timeout_s=5.0)
    np.testing.assert_allclose(state.positions_rad, goal, atol=arm.config.settle_tolerance_rad)


def test_a_non_numeric_command_is_refused(arm):
    with pytest.raises(InvalidCommandError):
        arm.send_joint_delta(["a"] * arm.n_joints)


# ---------------------------------------------------------------------- stop latch and faults
def test_stop_brakes_to_rest_and_latches_until_reset_fault(arm):
    delta = np.zeros(arm.n_joints)
    delta[0] = arm.config.max_step_rad
    start = arm.read_state().positions_rad[0]
    arm.send_joint_delta(delta)
    advance(arm, periods(arm, 0.08))
    assert abs(arm.read_state().velocities_rad_s[0]) > 0  # mid-motion
    arm.stop("test stop")
    assert arm.status is ArmStatus.FAULT and arm.fault_reason == "test stop"
    for command in (lambda: arm.send_joint_delta(delta), arm.enable, arm.settle):
        with pytest.raises(ArmStoppedError, match="reset_fault"):
            command()
    advance_until_rest(arm, max_seconds=2.0)
    rest = arm.read_state()
    assert np.all(np.abs(rest.velocities_rad_s) <= arm.config.settle_velocity_rad_s)
    assert start < rest.positions_rad[0] < start + delta[0]  # stopped short of the goal
    advance(arm, periods(arm, 0.1))
    np.testing.assert_allclose(  # holds
        arm.read_state().positions_rad, rest.positions_rad, atol=arm.config.settle_tolerance_rad
    )
    arm.reset_fault()
    assert arm.status is ArmStatus.INACTIVE and arm.fault_reason is None
    arm.enable()
    np.testing.assert_allclose(arm.goal_rad, arm.read_state().positions_rad, atol=1e-9)
    assert arm.send_joint_delta(-delta)[0] == pytest.approx(-delta[0])


def test_fault_refuses_commands_with_a_fault_error(arm):
    arm.fault("drive over-temperature")
    assert arm.status is ArmStatus.FAULT
    with pytest.raises(ArmFaultError, match="over-temperature") as info:
        arm.send_joint_delta(np.zeros(arm.n_joints))
    assert not isinstance(info.value, ArmStoppedError)
    arm.reset_fault()
    arm.enable()
    assert arm.status is ArmStatus.ACTIVE


# ---------------------------------------------------------------------- smoothing
def test_streamed_setpoints_respect_position_velocity_acceleration_and_jerk_limits(arm_factory, monkeypatch):
    with arm_factory() as arm:
        written = record_setpoints(arm, monkeypatch)
        cap = arm.config.max_step_rad
        sign = np.where(np.arange(arm.n_joints) % 2 == 0, 1.0, -1.0)
        arm.send_joint_delta(cap * sign)
        advance(arm, periods(arm, 0.1))
        arm.send_joint_delta(-cap * sign)  # reverse mid-motion: a re-plan
        advance(arm, periods(arm, 0.05))
        arm.send_joint_delta(cap * sign)
        arm.settle(timeout_s=10.0)
        desc, dt = arm.description, arm.config.dt_s
    assert len(written) > 10
    p = np.array([w[0] for w in written])
    v = np.array([w[1] for w in written])
    assert np.all(p >= desc.lower) and np.all(p <= desc.upper)
    assert np.all(np.abs(v) <= desc.max_velocity * (1 + RTOL) + ATOL)
    accel = np.diff(v, axis=0) / dt
    assert np.all(np.abs(accel) <= desc.max_acceleration * (1 + RTOL) + ATOL)
    jerk = np.diff(v, n=2, axis=0) / dt**2  # mean-acceleration change per period
    assert np.all(np.abs(jerk) <= desc.max_jerk * (1 + RTOL) + ATOL)
    assert np.all(np.abs(np.diff(p, axis=0)) <= desc.max_velocity * dt * (1 + RTOL) + ATOL)


def test_direct_motion_writes_the_goal_at_once_and_settles(arm_factory, monkeypatch, request):
    if request.node.callspec.params["arm_factory"] not in DIRECT_MOTION_BACKENDS:
        # real drives get no position jumps: such a backend must refuse the mode outright
        with pytest.raises(HalError, match="smooth"):
            arm_factory(ArmConfig(motion="direct"))
        return
    with arm_factory(ArmConfig(motion="direct")) as arm:
        written = record_setpoints(arm, monkeypatch)
        delta = np.zeros(arm.n_joints)
        delta[0] = np.radians(5.0)
        goal = arm.read_state().positions_rad + delta
        arm.send_joint_delta(delta)
        np.testing.assert_allclose(written[0][0], goal, atol=1e-12)
        state = arm.settle(timeout_s=5.0)
        np.testing.assert_allclose(state.positions_rad, goal, atol=arm.config.settle_tolerance_rad)


# ---------------------------------------------------------------------- watchdog
def test_the_command_watchdog_stops_an_arm_left_moving(arm_factory):
    # Wide margins around the 0.1 s timeout: a threaded backend's _advance() only sleeps.
    with arm_factory(ArmConfig(command_timeout_s=0.1)) as arm:
        delta = np.zeros(arm.n_joints)
        delta[0] = arm.config.max_step_rad
        arm.send_joint_delta(delta)
        advance(arm, periods(arm, 0.03))
        assert arm.status is ArmStatus.ACTIVE
        advance(arm, periods(arm, 0.2))
        assert arm.status is ArmStatus.FAULT and "watchdog" in arm.fault_reason
        with pytest.raises(ArmStoppedError, match="watchdog"):
            arm.send_joint_delta(delta)
        advance_until_rest(arm, max_seconds=2.0)
        assert np.all(np.abs(arm.read_state().velocities_rad_s) <= arm.config.settle_velocity_rad_s)


def test_the_watchdog_stays_quiet_while_commands_keep_coming_or_the_arm_rests(arm_factory):
    with arm_factory(ArmConfig(command_timeout_s=0.1)) as arm:
        small = np.zeros(arm.n_joints)
        small[0] = np.radians(0.2)
        for _ in range(periods(arm, 0.3) // 5):
            arm.send_joint_delta(small)
            advance(arm, 5)
        assert arm.status is ArmStatus.ACTIVE  # commands within the timeout: no stop
        arm.settle(timeout_s=5.0)  # waiting in settle() feeds the watchdog
        advance(arm, periods(arm, 0.2))  # at rest: the watchdog has nothing to stop
        assert arm.status is ArmStatus.ACTIVE


# ---------------------------------------------------------------------- camera
def test_camera_frames_are_rgb_uint8_with_a_timestamp(arm_factory):
    arm = arm_factory()
    if arm.camera is None:
        pytest.skip("this backend has no camera")
    with arm:
        assert arm.camera.is_open
        first = arm.camera.read()
        advance(arm, 1)
        second = arm.camera.read(max_age_s=5.0)
    for frame in (first, second):
        assert frame.image.ndim == 3 and frame.image.shape[2] == 3 and frame.image.dtype == np.uint8
        assert np.isfinite(frame.timestamp_s)
    assert second.timestamp_s >= first.timestamp_s
    assert not arm.camera.is_open


def test_stop_after_disable_mid_move_never_resumes_the_old_motion(arm_factory):
    with arm_factory() as arm:
        start = arm.read_state().positions_rad.copy()
        delta = np.zeros(arm.n_joints)
        delta[0] = np.radians(10.0)
        arm.send_joint_delta(delta)
        for _ in range(5):  # the move has begun
            arm._advance()
        arm.disable()
        held = arm.read_state().positions_rad.copy()
        arm.stop("e-stop on a disabled arm")
        for _ in range(100):  # 0.4 s at 250 Hz: ample time to finish the old 10-degree move
            arm._advance()
        now = arm.read_state().positions_rad
        assert abs(now[0] - held[0]) < np.radians(1.0)
        assert abs(now[0] - start[0]) < np.radians(5.0)
        assert arm.status is ArmStatus.FAULT
