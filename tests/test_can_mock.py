"""Simulated drives: first-order tracking under the velocity limit, answers on the bus, faults on demand."""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest

from hal.can.codec import MotorCommand, Special, get_codec
from hal.can.errors import FrameError
from hal.can.mock import MockArm, MockMotor, MockMotorBus, MockMotorConfig, unique_channel
from hal.can.motor_models import get_model
from robots.catalogue import get_robot

DT_S = 0.004


def _enabled_motor(model: str = "dm4310", tau_s: float = 0.02, vlim: float | None = None) -> MockMotor:
    motor = MockMotor(1, get_model(model), 0x11, config=MockMotorConfig(tau_s, vlim))
    motor.handle(motor.codec.special_frame(Special.ENABLE))
    return motor


def _command(motor: MockMotor, p: float, kp: float = 50.0, kd: float = 1.0) -> None:
    motor.handle(motor.codec.encode_command(MotorCommand(p, 0.0, kp, kd)).data)


def test_tracking_is_first_order_towards_the_commanded_position() -> None:
    tau = 0.02
    motor = _enabled_motor(tau_s=tau)
    _command(motor, 0.05)
    target = motor.command.position_rad
    for _ in range(10):
        motor.step(DT_S)
    expected = target * (1.0 - math.exp(-10 * DT_S / tau))
    assert motor.position_rad == pytest.approx(expected, rel=1e-9)
    for _ in range(200):
        motor.step(DT_S)
    assert motor.position_rad == pytest.approx(target, abs=1e-9)
    assert motor.velocity_rad_s == pytest.approx(0.0, abs=1e-6)


def test_speed_never_exceeds_the_velocity_limit() -> None:
    motor = _enabled_motor(vlim=2.0)
    _command(motor, 10.0)
    speeds = []
    for _ in range(100):
        motor.step(DT_S)
        speeds.append(abs(motor.velocity_rad_s))
    assert max(speeds) == pytest.approx(2.0)
    assert motor.position_rad == pytest.approx(2.0 * 100 * DT_S)


def test_a_disabled_motor_ignores_motion_commands() -> None:
    motor = MockMotor(1, get_model("dm4310"), 0x11)
    _command(motor, 1.0)
    motor.step(1.0)
    assert motor.position_rad == 0.0 and motor.commands_received == 1
    motor.handle(motor.codec.special_frame(Special.ENABLE))
    _command(motor, 1.0)
    motor.handle(motor.codec.special_frame(Special.DISABLE))
    motor.step(1.0)
    assert motor.position_rad == 0.0 and not motor.enabled


def test_over_temperature_is_reported_in_the_family_format_and_disables() -> None:
    motor = _enabled_motor("dm4340")
    motor.inject_over_temperature()
    fb = motor.codec.decode_feedback(motor.feedback_payload())
    assert fb.error_code == 0xC and "over-temperature" in fb.fault and fb.enabled is False
    motor.handle(motor.codec.special_frame(Special.ENABLE))
    assert not motor.enabled  # a faulted drive refuses to enable until cleared
    motor.clear_error()
    motor.handle(motor.codec.special_frame(Special.ENABLE))
    assert motor.enabled


@pytest.fixture()
def bus_pair():
    channel = unique_channel("test-mock")
    host = can.Bus(interface="virtual", channel=channel)
    drive_bus = can.Bus(interface="virtual", channel=channel)
    motors = [MockMotor(i, get_model("dm4310"), 0x10 + i) for i in (1, 2)]
    mock = MockMotorBus(drive_bus, motors, seed=3).start()
    yield host, mock
    mock.stop()
    host.shutdown()
    drive_bus.shutdown()


def _send(host: can.BusABC, motor_id: int, data: bytes) -> None:
    host.send(can.Message(arbitration_id=motor_id, data=data, is_extended_id=False))


def _recv_all(host: can.BusABC, window_s: float) -> list[can.Message]:
    out, end = [], time.monotonic() + window_s
    while (left := end - time.monotonic()) > 0:
        msg = host.recv(timeout=left)
        if msg is not None:
            out.append(msg)
    return out


CODEC = get_codec("mit", get_model("dm4310"))
ENABLE = CODEC.special_frame(Special.ENABLE)


def test_motors_answer_each_frame_on_their_feedback_id(bus_pair) -> None:
    host, _ = bus_pair
    _send(host, 1, ENABLE)
    _send(host, 2, ENABLE)
    replies = _recv_all(host, 0.3)
    assert sorted(m.arbitration_id for m in replies) == [0x11, 0x12]
    decoded = {m.arbitration_id: CODEC.decode_feedback(m.data) for m in replies}
    assert decoded[0x11].motor_id == 1 and decoded[0x12].motor_id == 2
    assert all(fb.enabled for fb in decoded.values())


def test_commands_over_the_bus_move_the_motor(bus_pair) -> None:
    host, mock = bus_pair
    _send(host, 1, ENABLE)
    for _ in range(40):
        _send(host, 1, CODEC.encode_command(MotorCommand(0.3, 0.0, 50.0, 1.0)).data)
        time.sleep(0.005)
    replies = [m for m in _recv_all(host, 0.2) if m.arbitration_id == 0x11]
    assert CODEC.decode_feedback(replies[-1].data).position_rad > 0.1
    assert mock.motors[2].position_rad == 0.0


def test_a_silent_motor_stops_answering_while_others_go_on(bus_pair) -> None:
    host, mock = bus_pair
    mock.set_silent(1)
    _send(host, 1, ENABLE)
    _send(host, 2, ENABLE)
    assert [m.arbitration_id for m in _recv_all(host, 0.3)] == [0x12]
    assert mock.motors[1].enabled  # it still hears commands


def test_a_delayed_motor_answers_no_earlier_than_the_delay(bus_pair) -> None:
    host, mock = bus_pair
    mock.set_delay(1, 0.15)
    sent = time.time()
    _send(host, 1, ENABLE)
    replies = _recv_all(host, 0.5)
    assert len(replies) == 1
    assert replies[0].timestamp - sent >= 0.15


def test_corrupt_answers_never_decode(bus_pair) -> None:
    host, mock = bus_pair
    mock.set_corrupt(1)
    for _ in range(50):
        _send(host, 1, ENABLE)
    replies = _recv_all(host, 0.4)
    assert len(replies) == 50
    for msg in replies:
        with pytest.raises(FrameError):
            CODEC.decode_feedback(msg.data)


def test_bus_off_silences_everything_until_cleared(bus_pair) -> None:
    host, mock = bus_pair
    mock.set_bus_off()
    _send(host, 1, ENABLE)
    _send(host, 2, ENABLE)
    assert _recv_all(host, 0.2) == []
    assert not mock.motors[1].enabled  # a bus-off drive hears nothing
    mock.clear_faults()
    _send(host, 1, ENABLE)
    assert len(_recv_all(host, 0.3)) == 1


def test_fault_injection_names_unknown_motors(bus_pair) -> None:
    _, mock = bus_pair
    with pytest.raises(KeyError, match="no mock motor with id 9"):
        mock.set_silent(9)


def test_mock_arm_starts_at_home_and_renders_through_its_plant() -> None:
    class Plant:
        def __init__(self) -> None:
            self.q = None

        def set_joint_positions(self, q_rad: np.ndarray) -> None:
            self.q = np.array(q_rad)

        def render(self) -> np.ndarray:
            return np.full((8, 8, 3), 7, dtype=np.uint8)

    puma = get_robot("puma560")
    plant = Plant()
    with MockArm(puma, plant=plant) as arm:
        np.testing.assert_allclose(arm.joint_positions(), puma.home, atol=1e-12)
        with arm.camera as camera:
            frame = camera.read()
        assert frame.image.shape == (8, 8, 3)
        np.testing.assert_allclose(plant.q, puma.home, atol=1e-12)


def test_mock_arm_runs_its_motors_thread_real_time_and_its_own_thread_as_it_was(capsys) -> None:
    """`mock-arm --rt-priority P`: the motors' thread at SCHED_FIFO P where the OS permits (else the refusal is
    printed); the command's own thread, which starts the camera after, is back at the scheduling it had."""
    import os
    import threading

    from reach_stack.cli import main

    seen: dict[str, int] = {}
    real_start = threading.Thread.start

    def start(thread: threading.Thread) -> None:
        real_start(thread)
        if thread.name == "mock-motor-bus" and thread.native_id is not None:
            seen["motors"] = os.sched_getscheduler(thread.native_id)

    threading.Thread.start = start
    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))  # not the default: restored, not reset
    try:
        assert main(["mock-arm", "--rt-priority", "10", "--duration", "0.6"]) == 0
        after = os.sched_getscheduler(0)
    finally:
        threading.Thread.start = real_start
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    out = capsys.readouterr().out
    assert "mock motors' threads: SCHED_FIFO 10" in out or "mock motors' threads: refused" in out
    if "SCHED_FIFO 10" in out:
        assert seen["motors"] == os.SCHED_FIFO
    assert after == os.SCHED_BATCH
