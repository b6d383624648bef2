"""CanArm on simulated motors over python-can's virtual bus: motion, watchdog, e-stop, fuzzing, limits.

Timing tests measure with the bus's own frame timestamps (a listening bus on the same channel)
and assert on percentiles over many trials, never on sleeps.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal.arm import ArmConfig
from hal.can.arm import CanArm, CanArmConfig
from hal.can.codec import Feedback, get_codec
from hal.can.errors import CalibrationFileError, CanBusError, CanConfigError, MotorNotAnsweringError
from hal.can.joint_map import JointMap
from hal.can.mock import FrameFuzzer, MockArm
from hal.can.motor_models import MotorModel
from hal.errors import ArmFaultError, ArmStoppedError
from hal.types import ArmStatus
from robots.catalogue import get_robot

PUMA = get_robot("puma560")
RATE_HZ = 250.0
PERIOD_S = 1.0 / RATE_HZ
DISABLE = bytes([0xFF] * 7 + [0xFD])


@contextlib.contextmanager
def rig(arm_config: ArmConfig | None = None, joint_map: JointMap | None = None, enable: bool = True,
        listen: bool = False, **can_kwargs) -> Iterator[tuple[CanArm, MockArm, can.BusABC | None]]:
    """A started MockArm, a connected (and enabled) CanArm on it, and optionally a listening bus."""
    mock = MockArm(PUMA, joint_map=joint_map).start()
    listener = can.Bus(interface="virtual", channel=mock.channel) if listen else None
    can_kwargs.setdefault("feedback_timeout_s", 0.5)  # generous unless a test is about the watchdog
    cfg = CanArmConfig(interface="virtual", channel=mock.channel, joint_map=joint_map, **can_kwargs)
    arm = CanArm(PUMA, arm_config or ArmConfig(control_rate_hz=RATE_HZ), cfg)
    try:
        arm.connect()
        if enable:
            arm.enable()
        yield arm, mock, listener
    finally:
        arm.close()
        if listener is not None:
            listener.shutdown()
        mock.close()


def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.001)
    return predicate()


def first_frame(listener: can.BusABC, match: Callable[[can.Message], bool], timeout_s: float = 2.0,
                seen: list[can.Message] | None = None) -> can.Message | None:
    """The first frame on `listener` satisfying `match` (frames read on the way go to `seen`)."""
    end = time.monotonic() + timeout_s
    while (left := end - time.monotonic()) > 0:
        msg = listener.recv(timeout=left)
        if msg is None:
            continue
        if seen is not None:
            seen.append(msg)
        if match(msg):
            return msg
    return None


def drain(listener: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := listener.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def silence_all(mock: MockArm) -> None:
    for motor in mock.motors:
        mock.bus.set_silent(motor.motor_id)


# ---------------------------------------------------------------------------------------- motion
def test_joint_deltas_move_the_simulated_motors_to_the_goal() -> None:
    with rig() as (arm, mock, _):
        delta = np.array([0.15, -0.1, 0.12, 0.1, -0.15, 0.17])
        applied = arm.send_joint_delta(delta)
        np.testing.assert_allclose(applied, delta)
        state = arm.settle(timeout_s=5.0)
        goal = PUMA.home + delta
        np.testing.assert_allclose(state.positions_rad, goal, atol=arm.config.settle_tolerance_rad)
        np.testing.assert_allclose(mock.joint_positions(), goal, atol=2e-3)
        assert arm.stats.feedback_accepted > 0 and arm.stats.rejected == 0


def test_read_state_is_the_motor_feedback_through_the_joint_map() -> None:
    data = JointMap.default_for(PUMA).to_dict()
    data["joints"][0].update(direction=-1, gear_ratio=2.0, zero_offset_rad=0.3)
    jmap = JointMap.from_dict(data)
    with rig(joint_map=jmap) as (arm, mock, _):
        arm.send_joint_delta(np.array([0.1, 0, 0, 0, 0, 0]))
        arm.settle(timeout_s=5.0)
        motor = mock.motors[0].position_rad
        assert motor == pytest.approx(-2.0 * (PUMA.home[0] + 0.1) + 0.3, abs=4e-3)
        assert arm.read_state().positions_rad[0] == pytest.approx(PUMA.home[0] + 0.1, abs=2e-3)


# ---------------------------------------------------------------------------------------- connect
def test_connect_fails_in_bounded_time_naming_the_silent_motor() -> None:
    mock = MockArm(PUMA).start()
    mock.bus.set_silent(3)
    arm = CanArm(PUMA, can_config=CanArmConfig(interface="virtual", channel=mock.channel, connect_timeout_s=0.3))
    try:
        start = time.monotonic()
        with pytest.raises(MotorNotAnsweringError, match=r"motor id 3 \(joint 'joint3'") as info:
            arm.connect()
        assert time.monotonic() - start < 0.3 + 0.7
        assert "motor id 2 " not in str(info.value)
        assert arm.status is ArmStatus.DISCONNECTED and arm.bus is None
    finally:
        mock.close()


def test_bad_bus_settings_and_files_are_clear_errors(tmp_path) -> None:
    arm = CanArm(PUMA, can_config=CanArmConfig(interface="no-such-interface", channel="x"))
    with pytest.raises(CanBusError, match="Valid interfaces: .*virtual"):
        arm.connect()
    assert arm.status is ArmStatus.DISCONNECTED
    with pytest.raises(CalibrationFileError, match="does not exist"):
        CanArm(PUMA, can_config=CanArmConfig(joint_map=tmp_path / "missing.json"))
    with pytest.raises(CanConfigError, match=r"stop_mode 'brake' is not valid; choose one of \['disable', 'hold'\]"):
        CanArm(PUMA, can_config=CanArmConfig(stop_mode="brake"))
    with pytest.raises(CanConfigError, match="kp=900.0 is outside motor model 'dm4340' range"):
        CanArm(PUMA, can_config=CanArmConfig(kp=900.0))
    with pytest.raises(CalibrationFileError, match="is for robot 'puma560'"):
        CanArm(get_robot("rv6sl"), can_config=CanArmConfig(joint_map=JointMap.default_for(PUMA)))


# ---------------------------------------------------------------------------------------- watchdog
def _is_feedback(msg: can.Message) -> bool:
    return msg.arbitration_id >= 0x11


def test_feedback_loss_sends_stop_frames_typically_within_half_a_period_of_the_timeout() -> None:
    timeout_s = 0.03
    lateness = []
    with rig(listen=True, feedback_timeout_s=timeout_s) as (arm, mock, listener):
        for _ in range(30):
            accepted = arm.stats.feedback_accepted
            mock.bus.clear_faults()
            assert wait_for(lambda a=accepted: arm.stats.feedback_accepted > a + 6)  # the motors answer again
            arm.reset_fault()
            arm.enable()
            sent = arm.stats.commands_sent
            assert wait_for(lambda s=sent: arm.stats.commands_sent > s)
            seen = drain(listener)
            mock.bus.set_bus_off()
            stop = first_frame(listener, lambda m: bytes(m.data) == DISABLE, seen=seen)
            assert stop is not None and arm.status is ArmStatus.FAULT
            assert "no fresh feedback" in arm.fault_reason
            last_feedback = max(m.timestamp for m in seen if _is_feedback(m))
            lateness.append(stop.timestamp - (last_feedback + timeout_s))
            with pytest.raises(ArmFaultError):
                arm.send_joint_delta(np.zeros(6))
    lateness = np.array(lateness)
    p50, p90 = np.percentile(lateness, [50, 90])
    assert lateness.min() >= 0.0  # never before the timeout
    # The watchdog wakes at the expiry instant, so the stop typically goes out within one period. A loaded
    # 2-core machine (the other test worker) delays thread wake-ups by milliseconds, so this test bounds the
    # lateness functionally (a watchdog checked only every few periods fails it); the one-period figure is
    # the benchmark's to measure on a quiet machine (`reach-stack bench adversarial`: e-stop p99).
    assert p50 <= PERIOD_S / 2 and p90 <= 3 * PERIOD_S, f"late by {np.round(np.sort(lateness) * 1e3, 2)} ms"


def test_one_silent_motor_faults_the_arm_naming_it() -> None:
    with rig(feedback_timeout_s=0.03) as (arm, mock, _):
        mock.bus.set_silent(5)
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, 2.0)
        assert "motor id(s) [5]" in arm.fault_reason


def test_a_drive_error_faults_the_arm_with_the_drive_message() -> None:
    with rig() as (arm, mock, _):
        mock.bus.inject_over_temperature(4)
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, 2.0)
        assert "motor id 4 (joint 'joint4') reports coil over-temperature (0xC)" in arm.fault_reason
        assert arm.motor_temperatures_c()[3] == pytest.approx(mock.motors[3].config.over_temperature_c)


def test_hold_mode_stops_with_position_commands_at_the_measured_pose() -> None:
    with rig(listen=True, stop_mode="hold", feedback_timeout_s=0.03) as (arm, mock, listener):
        measured = arm.read_state().positions_rad
        drain(listener)
        mock.bus.set_bus_off()
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, 2.0)
        time.sleep(3 * PERIOD_S)
        frames = [m for m in drain(listener) if m.arbitration_id == 1]
        assert frames and all(bytes(m.data) != DISABLE for m in frames)
        codec = get_codec("mit", arm.joint_map.joints[0].motor_model)
        held = codec.decode_command(frames[-1].data)
        assert held.position_rad == pytest.approx(measured[0], abs=1e-3)
        assert held.kp == pytest.approx(arm.can_config.kp, rel=1e-2)


# ---------------------------------------------------------------------------------------- e-stop
def _to_a_motor(msg: can.Message) -> bool:
    return 1 <= msg.arbitration_id <= 6


def test_estop_latency_p99_is_within_one_control_period() -> None:
    """stop() -> the first frame of the stop response (a braking setpoint, or disable at rest).

    Each stop() comes at a random phase of the control period (seeded), as an operator's would.
    """
    latencies = []
    phase = np.random.default_rng(7).uniform(0.0, PERIOD_S, size=1000)
    with rig(listen=True) as (arm, _, listener):
        for wait_s in phase:
            arm.reset_fault()
            arm.enable()
            drain(listener)
            time.sleep(wait_s)
            with arm._lock:  # no control period is half-way through its frames when the clock starts
                t0 = time.time()
                arm.stop("e-stop test")
            stop = first_frame(listener, lambda m, t=t0: _to_a_motor(m) and m.timestamp >= t, 1.0)
            assert stop is not None
            latencies.append(stop.timestamp - t0)
            with pytest.raises(ArmStoppedError):
                arm.send_joint_delta(np.zeros(6))
    p50, p99 = np.percentile(latencies, [50, 99])
    assert p99 <= PERIOD_S, f"e-stop latency p50 {p50 * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms"


def test_stop_while_moving_brakes_to_rest_then_disables() -> None:
    with rig(listen=True) as (arm, _, listener):
        arm.send_joint_delta(np.full(6, 0.17))
        assert wait_for(lambda: abs(arm.read_state().velocities_rad_s).max() > 0.2, 2.0)
        arm.stop()
        drain(listener)
        seen: list[can.Message] = []
        assert first_frame(listener, lambda m: bytes(m.data) == DISABLE, 3.0, seen) is not None
        braking = [m for m in seen if m.arbitration_id == 1 and bytes(m.data) != DISABLE]
        assert braking, "the smoother's braking setpoints were streamed before disabling"
        assert np.abs(arm.read_state().velocities_rad_s).max() < 0.05


# ---------------------------------------------------------------------------------------- fuzzing
def test_ten_thousand_corrupted_frames_never_change_state_and_are_all_counted() -> None:
    n = 10_000
    with rig(enable=False, feedback_timeout_s=60.0) as (arm, mock, _):
        silence_all(mock)
        time.sleep(5 * PERIOD_S)
        fuzzer = FrameFuzzer(arm.joint_map, seed=20240501)
        frames = fuzzer.frames(n)
        # Left out: look-alikes of genuine feedback (mostly bit flips inside the position/velocity bits).
        assert fuzzer.skipped < n // 4
        before_state, before = arm.read_state(), arm.stats.frames_received
        rejected_before, accepted_before = arm.stats.rejected, arm.stats.feedback_accepted
        injector = can.Bus(interface="virtual", channel=mock.channel)
        try:
            for msg in frames:
                injector.send(msg)
            assert wait_for(lambda: arm.stats.frames_received - before >= n, 30.0)
        finally:
            injector.shutdown()
        after = arm.read_state()
        np.testing.assert_array_equal(after.positions_rad, before_state.positions_rad)
        np.testing.assert_array_equal(after.velocities_rad_s, before_state.velocities_rad_s)
        assert after.timestamp_s == before_state.timestamp_s
        assert arm.stats.frames_received - before == n
        assert arm.stats.rejected - rejected_before == n
        assert arm.stats.feedback_accepted == accepted_before
        assert arm.stats.decode_errors > n // 10 and arm.stats.ignored_frames > n // 10
        mock.bus.clear_faults()  # the receive loop is alive: genuine feedback is taken again
        assert wait_for(lambda: arm.stats.feedback_accepted > accepted_before, 2.0)


def test_stale_reordered_and_implausible_feedback_is_dropped() -> None:
    with rig(enable=False, feedback_timeout_s=60.0) as (arm, mock, _):
        silence_all(mock)
        time.sleep(5 * PERIOD_S)
        jm = arm.joint_map.joints[0]
        codec = get_codec("mit", jm.motor_model)
        p0 = arm.joint_map.to_motor(arm.read_state().positions_rad, np.zeros(6))[0][0]
        injector = can.Bus(interface="virtual", channel=mock.channel, preserve_timestamps=True)

        def inject(position: float, timestamp: float) -> None:
            data = codec.encode_feedback(Feedback(jm.motor_id, position, 0.0, 0.0, 30.0, 30.0, enabled=True))
            injector.send(can.Message(arbitration_id=jm.feedback_id, data=data, is_extended_id=False,
                                      timestamp=timestamp))
            count = arm.stats.frames_received
            assert wait_for(lambda: arm.stats.frames_received > count, 2.0)

        try:
            now = time.time()
            inject(p0 + 0.001, now)  # fresh and plausible: taken
            assert arm.stats.feedback_accepted >= 1
            accepted = arm.stats.feedback_accepted
            inject(p0 + 0.002, now - 0.01)  # older than the last one taken
            inject(p0 + 0.003, now - 5.0)  # far too old
            inject(p0 + 5.0, now + 0.004)  # 5 rad in 4 ms: no motor moves that fast
            assert (arm.stats.reordered, arm.stats.stale, arm.stats.implausible) == (1, 1, 1)
            assert arm.stats.feedback_accepted == accepted
            q = arm.read_state().positions_rad[0]
            assert q == pytest.approx(PUMA.home[0] + 0.001, abs=4e-4)
        finally:
            injector.shutdown()


# ---------------------------------------------------------------------------------------- bus errors
def test_send_failures_are_retried_then_fault_the_arm(monkeypatch: pytest.MonkeyPatch) -> None:
    with rig() as (arm, _, _):
        real_send = arm.bus.send
        failures = {"left": 2}

        def flaky(msg: can.Message, timeout: float | None = None) -> None:
            if failures["left"] > 0:
                failures["left"] -= 1
                raise can.CanOperationError("Transmit buffer full")
            real_send(msg, timeout)

        monkeypatch.setattr(arm.bus, "send", flaky)
        assert wait_for(lambda: failures["left"] == 0, 2.0)
        time.sleep(5 * PERIOD_S)
        assert arm.status is ArmStatus.ACTIVE and arm.stats.send_failures == 2

        def broken(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("No buffer space available")

        monkeypatch.setattr(arm.bus, "send", broken)
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, 2.0)
        assert "failed 4 times" in arm.fault_reason and "No buffer space" in arm.fault_reason
        with pytest.raises(ArmFaultError):
            arm.send_joint_delta(np.zeros(6))


def test_on_a_failing_bus_stop_frames_try_every_motor_once_per_period_without_retries(
        monkeypatch: pytest.MonkeyPatch) -> None:
    with rig() as (arm, _, _):
        tries: list[tuple[int, float | None, float]] = []

        def broken(msg: can.Message, timeout: float | None = None) -> None:
            tries.append((msg.arbitration_id, timeout, time.perf_counter()))
            raise can.CanOperationError("No buffer space available")

        monkeypatch.setattr(arm.bus, "send", broken)
        assert wait_for(lambda: arm.status is ArmStatus.FAULT, 2.0)
        time.sleep(2 * PERIOD_S)
        t0 = time.perf_counter()
        time.sleep(20 * PERIOD_S)
        t1 = time.perf_counter()
        stop_tries = [(motor, timeout) for motor, timeout, t in list(tries) if t0 <= t <= t1]
        motors = [jm.motor_id for jm in arm.joint_map.joints]
        first = [motor for motor, _ in stop_tries].index(motors[0])
        rounds = [stop_tries[i:i + len(motors)] for i in range(first, len(stop_tries) - len(motors) + 1,
                                                                len(motors))]
        assert len(rounds) >= 2 and all([motor for motor, _ in r] == motors for r in rounds)  # each once, in order
        assert len(stop_tries) <= ((t1 - t0) / PERIOD_S + 2) * len(motors)  # one round per period, no more
        assert all(timeout <= PERIOD_S / len(motors) + 1e-12 for _, timeout in stop_tries)


def test_error_frames_in_a_row_fault_the_arm() -> None:
    with rig(feedback_timeout_s=60.0, max_bus_errors=20) as (arm, mock, _):
        silence_all(mock)
        injector = can.Bus(interface="virtual", channel=mock.channel)
        try:
            for _ in range(19):
                injector.send(can.Message(is_error_frame=True))
            assert wait_for(lambda: arm.stats.error_frames == 19, 2.0)
            time.sleep(3 * PERIOD_S)
            assert arm.status is ArmStatus.ACTIVE
            injector.send(can.Message(is_error_frame=True))
            assert wait_for(lambda: arm.status is ArmStatus.FAULT, 2.0)
            assert "20 bus errors in a row" in arm.fault_reason
        finally:
            injector.shutdown()


# ---------------------------------------------------------------------------------------- limits
def test_out_of_range_command_values_are_clamped_and_reported(caplog: pytest.LogCaptureFixture) -> None:
    slow = MotorModel("slow-test", -12.5, 12.5, -0.2, 0.2, -10.0, 10.0, feedback_layout="damiao")
    data = JointMap.default_for(PUMA).to_dict()
    data["motor_models"] = [vars(slow)]
    data["joints"][0]["motor_model"] = "slow-test"
    jmap = JointMap.from_dict(data)
    with caplog.at_level(logging.WARNING, logger="hal.can.arm"), rig(joint_map=jmap, listen=True) as (
            arm, _, listener):
        drain(listener)
        arm.send_joint_delta(np.array([0.17, 0, 0, 0, 0, 0]))
        assert wait_for(lambda: arm.stats.codec_clamps > 0, 2.0)
        assert arm.last_codec_clamp.joint == "joint1" and arm.last_codec_clamp.fields == ("v",)
        assert "clamped to the motor model's range" in caplog.text
        codec = get_codec("mit", slow)
        time.sleep(10 * PERIOD_S)
        speeds = [codec.decode_command(m.data).velocity_rad_s for m in drain(listener)
                  if m.arbitration_id == 1 and bytes(m.data) != DISABLE]
        assert max(speeds) == pytest.approx(0.2) and min(speeds) >= 0.0  # clamped, never wrapped


def test_joint_limits_are_never_exceeded_under_any_command_sequence() -> None:
    jmap = JointMap.default_for(PUMA)
    codec = get_codec("mit", jmap.joints[0].motor_model)
    step = (jmap.joints[0].motor_model.p_max_rad - jmap.joints[0].motor_model.p_min_rad) / 65535
    tol = step / 2 + 1e-9  # the 16-bit position field cannot say anything finer
    commands = st.lists(st.tuples(st.sampled_from(["delta", "positions"]),
                                  st.lists(st.floats(-20.0, 20.0), min_size=6, max_size=6),
                                  st.integers(0, 6)), min_size=1, max_size=8)
    checked: list[int] = []
    with rig(listen=True) as (arm, mock, listener):

        @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
        @given(commands)
        def run(sequence: list[tuple[str, list[float], int]]) -> None:
            for kind, values, periods in sequence:
                sender = arm.send_joint_delta if kind == "delta" else arm.send_joint_positions
                goal = sender(np.array(values))
                assert np.all(arm.goal_rad >= PUMA.lower) and np.all(arm.goal_rad <= PUMA.upper), goal
                time.sleep(periods * PERIOD_S)
                actual = mock.joint_positions()
                assert np.all(actual >= PUMA.lower - tol) and np.all(actual <= PUMA.upper + tol)
            sent = [m for m in drain(listener) if 1 <= m.arbitration_id <= 6 and codec.classify(m.data) is None]
            checked.append(len(sent))
            for msg in sent:
                joint = msg.arbitration_id - 1
                q = (codec.decode_command(msg.data).position_rad - jmap.joints[joint].zero_offset_rad)
                assert PUMA.lower[joint] - tol <= q <= PUMA.upper[joint] + tol

        run()
    assert sum(checked) > 100  # the property was checked on many real command frames


# ---------------------------------------------------------------------------------------- real bus
REAL_INTERFACE = os.environ.get("REACH_STACK_CAN_INTERFACE")


@pytest.mark.hardware
@pytest.mark.skipif(REAL_INTERFACE is None, reason="needs a real CAN bus: set REACH_STACK_CAN_INTERFACE "
                    "(and REACH_STACK_CAN_CHANNEL), e.g. socketcan / vcan0")
def test_motion_over_a_real_bus() -> None:
    channel = os.environ.get("REACH_STACK_CAN_CHANNEL")
    mock = MockArm(PUMA, interface=REAL_INTERFACE, channel=channel).start()
    arm = CanArm(PUMA, can_config=CanArmConfig(interface=REAL_INTERFACE, channel=channel))
    try:
        arm.connect()
        arm.enable()
        arm.send_joint_delta(np.full(6, 0.05))
        state = arm.settle(timeout_s=5.0)
        np.testing.assert_allclose(state.positions_rad, PUMA.home + 0.05, atol=2e-3)
    finally:
        arm.close()
        mock.close()


def test_hold_stop_keeps_commanding_the_pose_where_the_stop_found_the_arm() -> None:
    with rig(listen=True, stop_mode="hold") as (arm, mock, listener):
        arm.stop("hold test")
        codec = get_codec(arm.joint_map.codec, arm.joint_map.joints[0].motor_model)
        motor_id = arm.joint_map.joints[0].motor_id
        assert wait_for(lambda: arm.stats.stop_frames_sent > 12)  # braking is over: hold frames flow
        drain(listener)
        first = first_frame(listener, lambda m: m.arbitration_id == motor_id and codec.classify(bytes(m.data)) is None)
        assert first is not None
        held = codec.decode_command(bytes(first.data)).position_rad
        mock.motors[0].position_rad += 0.2  # the arm sags or is pushed: the hold target must not follow it
        time.sleep(0.1)
        drain(listener)
        later = first_frame(listener, lambda m: m.arbitration_id == motor_id and codec.classify(bytes(m.data)) is None)
        assert later is not None
        assert abs(codec.decode_command(bytes(later.data)).position_rad - held) < 1e-3


def test_stats_counts_from_many_threads_lose_no_increment() -> None:
    import threading

    from hal.can.arm import CanArmStats

    stats = CanArmStats()
    threads = [threading.Thread(target=lambda: [stats.count("frames_received") for _ in range(20_000)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert stats.frames_received == 80_000
    with pytest.raises(AttributeError):
        stats.count("no_such_counter")
