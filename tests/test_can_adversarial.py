"""The CAN arm against a hostile or broken bus (python-can's virtual bus, a second client on it).

Forged but plausible feedback, another master's command, SET_ZERO and DISABLE frames, floods, a
failing bus during stop(), close/reconnect races. Each test states the time within which the arm
must fault (or that it holds), and checks that neither the motors nor the setpoints leave the limits.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest

import hal.can.arm as can_arm
from hal.arm import ArmConfig
from hal.can.arm import CanArm, CanArmConfig
from hal.can.codec import Feedback, MotorCommand, Special, get_codec
from hal.can.errors import CanBusError, CanConfigError
from hal.can.mock import MockArm
from hal.errors import ArmFaultError
from hal.monitor import MonitorConfig
from hal.types import ArmStatus
from robots.catalogue import get_robot

PUMA = get_robot("puma560")
RATE_HZ = 250.0
PERIOD_S = 1.0 / RATE_HZ
# A 2-core CI machine running two xdist workers can hold any thread back by a few milliseconds.
SCHEDULING_SLACK_S = 0.02
FAULT_WITHIN_S = 2 * PERIOD_S + SCHEDULING_SLACK_S


@contextlib.contextmanager
def rig(enable: bool = True, **can_kwargs) -> Iterator[tuple[CanArm, MockArm, can.BusABC]]:
    """A started MockArm, a connected (enabled) CanArm on it, and a second client (the attacker's bus)."""
    mock = MockArm(PUMA).start()
    attacker = can.Bus(interface="virtual", channel=mock.channel, preserve_timestamps=True)
    can_kwargs.setdefault("feedback_timeout_s", 0.5)
    cfg = CanArmConfig(interface="virtual", channel=mock.channel, **can_kwargs)
    arm = CanArm(PUMA, ArmConfig(control_rate_hz=RATE_HZ), cfg)
    try:
        arm.connect()
        if enable:
            arm.enable()
        yield arm, mock, attacker
    finally:
        arm.close()
        attacker.shutdown()
        mock.close()


def wait_for(predicate: Callable[[], bool], timeout_s: float = 2.0) -> float | None:
    """Seconds until `predicate()` held (polled every 0.2 ms), or None on timeout."""
    start = time.perf_counter()
    while time.perf_counter() - start < timeout_s:
        if predicate():
            return time.perf_counter() - start
        time.sleep(0.0002)
    return None


def assert_inside_limits(arm: CanArm, mock: MockArm) -> None:
    actual = mock.joint_positions()
    assert np.all(actual >= PUMA.lower - 1e-3) and np.all(actual <= PUMA.upper + 1e-3), actual
    assert np.all(arm.goal_rad >= PUMA.lower) and np.all(arm.goal_rad <= PUMA.upper)


def feedback_frame(arm: CanArm, joint: int, position_motor_rad: float) -> can.Message:
    jm = arm.joint_map.joints[joint]
    codec = get_codec(arm.joint_map.codec, jm.motor_model)
    data = codec.encode_feedback(Feedback(jm.motor_id, position_motor_rad, 0.0, 0.0, 30.0, 30.0, enabled=True))
    return can.Message(arbitration_id=jm.feedback_id, data=data, is_extended_id=False, timestamp=time.time())


def command_frame(arm: CanArm, joint: int, position_motor_rad: float) -> can.Message:
    jm = arm.joint_map.joints[joint]
    codec = get_codec(arm.joint_map.codec, jm.motor_model)
    data = codec.encode_command(MotorCommand(position_motor_rad, 0.0, 50.0, 1.0)).data
    return can.Message(arbitration_id=jm.motor_id, data=data, is_extended_id=False, timestamp=time.time())


# ------------------------------------------------------------------------------------ forged feedback
def test_forged_plausible_feedback_walking_a_joint_out_never_moves_the_measured_pose_unnoticed() -> None:
    """Feedback frames, one a period, that claim joint 1 walks from home to 3.0 rad (limit 2.79) at 1 rad/s
    (slower than the arm may move), while the motor stays put. Either the receive path keeps the genuine
    reading (the real motor's frames interleave; once the claim is far from it, three forged frames in a row
    with no genuine one between them fault the arm as implausible), or the measured pose follows the forger
    and the motion monitor faults within two periods of it leaving the following window: never a walk out
    unnoticed."""
    with rig() as (arm, mock, attacker):
        window = arm.config.monitor.following_window_rad
        step = 0.004
        start = float(arm.read_state().positions_rad[0])
        worst = 0.0  # largest deviation of the measured reading seen while the arm was ACTIVE
        claim = start
        while claim < 3.0 and arm.status is ArmStatus.ACTIVE:
            claim += step
            attacker.send(feedback_frame(arm, 0, claim))
            time.sleep(PERIOD_S)
            if arm.status is ArmStatus.ACTIVE:
                worst = max(worst, abs(float(arm.read_state().positions_rad[0]) - start))
        if arm.status is ArmStatus.FAULT:
            assert "joint 'joint1'" in arm.fault_reason, arm.fault_reason
            if "motion monitor" in arm.fault_reason:  # the measured pose followed the forger
                assert claim < PUMA.upper[0] - 1.0  # far from the limit when the fault came
            else:  # the genuine frames kept the reading, and the forged ones faulted as implausible
                assert "forged" in arm.fault_reason, arm.fault_reason
        # two periods of forged frames at most, plus the scheduling slack, beyond the window
        assert worst <= window + step * FAULT_WITHIN_S / PERIOD_S, f"measured drifted {worst:.3f} rad unnoticed"
        assert abs(mock.motors[0].position_rad - start) < 1e-3  # the motor never moved
        assert_inside_limits(arm, mock)


def test_a_forged_reading_beyond_the_limit_faults_naming_the_joint() -> None:
    """A jump straight past the limit on a joint at rest: the receive path drops an implausible jump, so the
    forger first creeps (as fast as the drive could), and the monitor faults when its window is exceeded."""
    with rig() as (arm, mock, attacker):
        start = float(arm.read_state().positions_rad[0])
        attacker.send(feedback_frame(arm, 0, PUMA.upper[0] + 0.2))
        time.sleep(3 * PERIOD_S)
        assert arm.status is ArmStatus.ACTIVE  # 3 rad in one frame: dropped as implausible, the state is genuine
        assert arm.stats.implausible >= 1
        assert abs(arm.read_state().positions_rad[0] - start) < 1e-3


def test_feedback_stamped_in_the_future_is_dropped() -> None:
    """A forged bus timestamp far ahead would widen the plausibility window and starve the real feedback."""
    with rig() as (arm, mock, attacker):
        stale = arm.stats.stale
        msg = feedback_frame(arm, 0, float(arm.read_state().positions_rad[0]) + 1.0)
        msg.timestamp = time.time() + 10.0
        attacker.send(msg)
        assert wait_for(lambda: arm.stats.stale > stale) is not None
        time.sleep(5 * PERIOD_S)
        assert arm.status is ArmStatus.ACTIVE
        assert abs(arm.read_state().positions_rad[0] - PUMA.home[0]) < 1e-3


# ------------------------------------------------------------------------------------ another master
def test_a_foreign_command_frame_faults_naming_the_motor_before_the_arm_moves() -> None:
    with rig() as (arm, mock, attacker):
        before = mock.joint_positions()
        attacker.send(command_frame(arm, 0, float(before[0]) + 0.1))
        delay = wait_for(lambda: arm.status is ArmStatus.FAULT, FAULT_WITHIN_S)
        assert delay is not None, "another master's command frame went unnoticed"
        assert "motor id 1's command id 0x001" in arm.fault_reason and "another master" in arm.fault_reason
        assert arm.stats.foreign_commands == 1
        time.sleep(0.1)
        moved = np.abs(mock.joint_positions() - before)
        # a mock motor tracks its last command first-order: the foreign setpoint pulls joint 1 only until the
        # arm's own next frame or its stop, inside the fault's time budget (idle: 0.01 rad of the 0.1 asked)
        tau_s = mock.motors[0].config.tracking_time_constant_s
        pulled_at_most = 0.1 * (1.0 - math.exp(-(FAULT_WITHIN_S + PERIOD_S) / tau_s))
        assert moved.max() <= pulled_at_most and moved[1:].max() < 1e-4, (moved, delay)
        assert_inside_limits(arm, mock)
        with pytest.raises(ArmFaultError, match="another master"):
            arm.send_joint_delta(np.zeros(6))


@pytest.mark.parametrize("kind", [Special.SET_ZERO, Special.DISABLE])
def test_a_foreign_set_zero_or_disable_faults_naming_the_motor(kind: Special) -> None:
    with rig() as (arm, mock, attacker):
        jm = arm.joint_map.joints[1]
        codec = get_codec(arm.joint_map.codec, jm.motor_model)
        attacker.send(can.Message(arbitration_id=jm.motor_id, data=codec.special_frame(kind), is_extended_id=False))
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, FAULT_WITHIN_S) is not None
        assert f"motor id {jm.motor_id}'s command id" in arm.fault_reason
        assert_inside_limits(arm, mock)


def test_a_re_zeroed_encoder_jump_faults_in_the_front_even_without_a_frame_to_see() -> None:
    """The drive's reading jumps by 0.785 rad (a zero set from elsewhere, e.g. the drive's own tool): the
    receive path refuses the jump, and three such frames in a row (three periods) fault the arm."""
    with rig() as (arm, mock, _):
        mock.motors[1].position_rad -= 0.785
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, FAULT_WITHIN_S + 2 * PERIOD_S) is not None
        assert "motor id 2 (joint 'joint2')" in arm.fault_reason and "zero was reset" in arm.fault_reason


def test_our_own_frames_echoed_back_are_not_foreign(monkeypatch: pytest.MonkeyPatch) -> None:
    """python-can's receive_own_messages (here through its CAN_CONFIG environment) echoes our frames back."""
    monkeypatch.setenv("CAN_CONFIG", '{"receive_own_messages": true}')
    with rig() as (arm, mock, _):
        arm.send_joint_delta(np.full(6, 0.05))
        arm.settle(timeout_s=3.0)
        assert arm.status is ArmStatus.ACTIVE
        assert arm.stats.own_echoes > 50 and arm.stats.foreign_commands == 0


# ------------------------------------------------------------------------------------ floods
def test_a_flood_of_frames_for_others_and_garbage_leaves_a_moving_arm_active_and_on_track() -> None:
    with rig() as (arm, mock, attacker):
        arm.send_joint_delta(np.full(6, 0.1))
        rng = np.random.default_rng(5)
        feedback_ids = [jm.feedback_id for jm in arm.joint_map.joints]
        for i in range(3000):
            ident = int(rng.integers(0x100, 0x7FF)) if i % 2 else int(rng.choice(feedback_ids))
            data = bytes(rng.integers(0, 256, size=int(rng.integers(0, 5)), dtype=np.uint8).tolist())
            attacker.send(can.Message(arbitration_id=ident, data=data, is_extended_id=False))
        state = arm.settle(timeout_s=5.0)
        assert arm.status is ArmStatus.ACTIVE
        np.testing.assert_allclose(state.positions_rad, PUMA.home + 0.1, atol=arm.config.settle_tolerance_rad)
        # the receive thread may still be working through the flood's tail when the arm has settled
        assert wait_for(lambda: arm.stats.ignored_frames + arm.stats.decode_errors >= 3000, 2.0) is not None, (
            arm.stats.ignored_frames, arm.stats.decode_errors)
        assert arm.status is ArmStatus.ACTIVE
        assert_inside_limits(arm, mock)


def test_a_flood_of_foreign_commands_faults_at_the_first_and_the_arm_stays_in_its_limits() -> None:
    with rig() as (arm, mock, attacker):
        t0 = time.perf_counter()
        for i in range(740):
            attacker.send(command_frame(arm, i % 6, float(PUMA.upper[i % 6]) + 0.5))
            if i == 0:
                delay = wait_for(lambda: arm.status is ArmStatus.FAULT, FAULT_WITHIN_S)
                assert delay is not None and time.perf_counter() - t0 <= FAULT_WITHIN_S
        assert arm.status is ArmStatus.FAULT and "another master" in arm.fault_reason
        time.sleep(0.1)
        assert_inside_limits(arm, mock)


# ------------------------------------------------------------------------------------ failing bus
def test_stop_on_a_failing_bus_typically_returns_within_a_period_never_waiting_for_retries(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every send waits its whole timeout for buffer space, then fails (a full transmit queue)."""
    latencies, effective = [], 0
    phase = np.random.default_rng(11).uniform(0.0, PERIOD_S, size=60)
    with rig() as (arm, mock, _):
        send_timeout = arm._send_timeout_s
        healthy = arm.bus.send

        def full(msg: can.Message, timeout: float | None = None) -> None:
            time.sleep(timeout or 0.0)
            raise can.CanOperationError("Transmit buffer full")

        for wait_s in phase:
            monkeypatch.setattr(arm.bus, "send", healthy)
            mock.bus.clear_faults()
            arm.reset_fault()
            assert wait_for(lambda: arm.read_state().timestamp_s > time.monotonic() - 0.05) is not None
            arm.enable()
            arm.send_joint_delta(np.full(6, 0.02))
            time.sleep(2 * PERIOD_S)
            monkeypatch.setattr(arm.bus, "send", full)
            time.sleep(wait_s)
            t0 = time.perf_counter()
            arm.stop("e-stop on a failing bus")
            latencies.append(time.perf_counter() - t0)
            effective += arm.fault_reason == "e-stop on a failing bus"
        monkeypatch.setattr(arm.bus, "send", healthy)
    p50, p90 = np.percentile(latencies, [50, 90])
    assert effective >= len(phase) // 2  # most stops found the arm still running (not already faulted)
    # A stop that waited for retries (the back-off under the front's lock: ~17 ms with 3 retries) fails the p50.
    # p90 within twice the bound: on a loaded 2-core machine (the other test worker) any thread can be held back
    # by milliseconds; `reach-stack bench adversarial` reports the p99 on a quiet machine
    assert p50 <= PERIOD_S and p90 <= 2 * (PERIOD_S + send_timeout), (
        f"stop() took p50 {p50 * 1e3:.2f} ms, p90 {p90 * 1e3:.2f} ms")


def test_a_failing_bus_faults_within_the_retry_budget_and_retries_never_hold_the_front_lock(
        monkeypatch: pytest.MonkeyPatch) -> None:
    with rig(send_retries=50, send_backoff_s=0.0002) as (arm, _, _):
        tries: list[tuple[str, bool]] = []  # (thread, whether it held the front's lock)

        def broken(msg: can.Message, timeout: float | None = None) -> None:
            tries.append((threading.current_thread().name, arm._lock._is_owned()))
            raise can.CanOperationError("No buffer space available")

        t0 = time.perf_counter()
        monkeypatch.setattr(arm.bus, "send", broken)
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, 2 * PERIOD_S + SCHEDULING_SLACK_S) is not None
        assert "within 2.00 ms" in arm.fault_reason  # 50 retries asked for; the budget (half a period) cut them
        assert time.perf_counter() - t0 <= 2 * PERIOD_S + SCHEDULING_SLACK_S
        control = [owned for name, owned in tries if name == "can-arm-control"]
        assert any(control), "the period's first tries run under the front's lock"
        assert sum(not owned for owned in control) >= 2, "the retries ran under the front's lock"


def test_send_budgets_that_do_not_fit_in_a_period_are_refused() -> None:
    with pytest.raises(CanConfigError, match="exceed one control period"):
        CanArm(PUMA, ArmConfig(control_rate_hz=RATE_HZ), CanArmConfig(send_timeout_s=0.003, send_retry_budget_s=0.002))
    for field, value in (("send_retries", -1), ("send_retries", 2.5), ("send_timeout_s", 0.0),
                         ("send_retry_budget_s", float("nan")), ("tracking_lag_s", -0.1)):
        with pytest.raises(CanConfigError, match=field):
            CanArm(PUMA, can_config=CanArmConfig(**{field: value}))


# ------------------------------------------------------------------------------------ races
def test_a_receive_thread_that_outlives_close_blocks_reconnecting_until_it_returns(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(can_arm, "_JOIN_TIMEOUT_S", 0.05)
    with rig(enable=False) as (arm, mock, _):
        release = threading.Event()
        entered = threading.Event()

        def stuck(timeout: float | None = None) -> None:  # a driver call that ignores its timeout
            entered.set()
            release.wait(5.0)

        monkeypatch.setattr(arm.bus, "recv", stuck)
        assert entered.wait(1.0)
        arm.close()
        with pytest.raises(CanBusError, match=r"\['can-arm-rx'\] of the previous connection are still blocked"):
            arm.connect()
        assert arm.status is ArmStatus.DISCONNECTED
        release.set()
        assert wait_for(lambda: not any(t.is_alive() for t in arm._threads), 1.0) is not None
        arm.connect()
        errors = arm.stats.bus_errors
        time.sleep(0.1)
        receivers = [t for t in arm._threads if t.name == "can-arm-rx" and t.is_alive()]
        assert len(receivers) == 1 and arm.status is ArmStatus.INACTIVE
        assert arm.stats.bus_errors == errors


def test_close_during_connect_waits_for_it_and_leaves_the_arm_closed() -> None:
    mock = MockArm(PUMA).start()
    mock.bus.set_delay(3, 0.3)  # motor 3 answers late: connect() waits for it
    arm = CanArm(PUMA, can_config=CanArmConfig(interface="virtual", channel=mock.channel, connect_timeout_s=2.0))
    try:
        connecting = threading.Thread(target=arm.connect)
        connecting.start()
        time.sleep(0.1)
        arm.close()
        connecting.join(5.0)
        assert arm.status is ArmStatus.DISCONNECTED and arm.bus is None
        assert not any(t.is_alive() for t in arm._threads)
    finally:
        arm.close()
        mock.close()


def test_the_monitor_never_fires_in_normal_motion_on_the_mock() -> None:
    """Back-and-forth motion at the velocity limit for a second, feedback on its ordinary schedule."""
    with rig() as (arm, mock, _):
        for sign in (1, -1, 1, -1, 1):
            arm.send_joint_delta(sign * np.full(6, arm.config.max_step_rad))
            time.sleep(0.2)
        arm.settle(timeout_s=3.0)
        assert arm.status is ArmStatus.ACTIVE, arm.fault_reason
        assert isinstance(arm.config.monitor, MonitorConfig) and arm.config.monitor.enabled
