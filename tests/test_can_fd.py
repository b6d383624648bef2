"""CAN FD in the MIT path: validated settings, FD frames both ways on python-can's virtual bus in FD mode."""

from __future__ import annotations

import logging
import time

import can
import numpy as np
import pytest

from hal.arm import ArmConfig
from hal.can.arm import CanArm, CanArmConfig
from hal.can.bus import open_bus
from hal.can.errors import CanBusError, CanConfigError
from hal.can.mock import MockArm, MockCanArm
from hal.can.scan import scan
from robots.catalogue import get_robot

PUMA = get_robot("puma560")


@pytest.mark.parametrize(("kwargs", "says"), [
    ({"data_bitrate": 5_000_000}, "CAN FD settings: set fd=True"),
    ({"bitrate_switch": True}, "CAN FD settings: set fd=True"),
    ({"fd": True, "bitrate": 1_000_000, "data_bitrate": 500_000}, "below bitrate"),
    ({"fd": True, "data_bitrate": -1}, "data_bitrate must be a positive integer"),
    ({"fd": "yes"}, "fd must be True or False"),
])
def test_fd_settings_are_validated(kwargs, says: str) -> None:
    with pytest.raises(CanConfigError, match=says):
        CanArm(PUMA, can_config=CanArmConfig(**kwargs))


def test_a_classic_bus_is_refused_when_fd_is_asked() -> None:
    with pytest.raises(CanBusError, match="opened a classic CAN bus"):
        open_bus("virtual", "fd-refused", fd=True, protocol=can.CanProtocol.CAN_20)


def test_fd_frames_round_trip_on_a_virtual_fd_bus() -> None:
    cfg = CanArmConfig(fd=True, bitrate=1_000_000, data_bitrate=5_000_000, feedback_timeout_s=0.5)
    arm = MockCanArm(PUMA, ArmConfig(control_rate_hz=250.0), cfg)
    with arm:
        listener = open_bus("virtual", arm.mock.channel, fd=True)
        try:
            assert arm.bus.protocol is can.CanProtocol.CAN_FD
            start = arm.read_state().positions_rad
            arm.send_joint_delta(np.full(arm.n_joints, 0.02))
            seen = []
            end = time.monotonic() + 1.0
            while time.monotonic() < end and len(seen) < 50:
                if (msg := listener.recv(timeout=0.1)) is not None:
                    seen.append(msg)
            arm.settle()
            moved = arm.read_state().positions_rad - start
        finally:
            listener.shutdown()
    commands = [m for m in seen if m.arbitration_id in arm.joint_map.motor_ids]
    feedback = [m for m in seen if m.arbitration_id in {j.feedback_id for j in arm.joint_map.joints}]
    assert commands and all(m.is_fd and m.bitrate_switch for m in commands)
    assert feedback and all(m.is_fd for m in feedback)
    assert moved == pytest.approx(np.full(arm.n_joints, 0.02), abs=2e-3)


def test_bitrate_switch_off_sends_fd_frames_without_it() -> None:
    arm = MockCanArm(PUMA, ArmConfig(control_rate_hz=250.0), CanArmConfig(fd=True, bitrate_switch=False))
    with arm:
        listener = open_bus("virtual", arm.mock.channel, fd=True)
        try:
            msg = listener.recv(timeout=1.0)
            while msg is not None and msg.arbitration_id not in arm.joint_map.motor_ids:
                msg = listener.recv(timeout=1.0)
        finally:
            listener.shutdown()
    assert msg is not None and msg.is_fd and not msg.bitrate_switch


def test_a_classic_arm_does_not_take_fd_frames_as_feedback(caplog: pytest.LogCaptureFixture) -> None:
    arm = MockCanArm(PUMA, ArmConfig(control_rate_hz=250.0), CanArmConfig(feedback_timeout_s=0.5))
    with arm:
        jm = arm.joint_map.joints[0]
        forged = arm.mock.motors[0].feedback_payload()
        sender = can.Bus(interface="virtual", channel=arm.mock.channel)
        ignored = arm.stats.ignored_frames
        with caplog.at_level(logging.WARNING, logger="hal.can.arm"):
            sender.send(can.Message(arbitration_id=jm.feedback_id, data=forged, is_extended_id=False, is_fd=True))
            end = time.monotonic() + 2.0
            while arm.stats.ignored_frames == ignored and time.monotonic() < end:
                time.sleep(0.002)
        sender.shutdown()
    assert arm.stats.ignored_frames > ignored
    assert "configured for classic CAN" in caplog.text


def test_scan_finds_motors_on_an_fd_bus() -> None:
    with MockArm(PUMA, fd=True) as mock:
        bus = open_bus("virtual", mock.channel, fd=True)
        try:
            found = scan(bus, range(1, 8))
        finally:
            bus.shutdown()
    assert [i.motor_id for i in found] == [1, 2, 3, 4, 5, 6] and all(i.control_mode == "mit" for i in found)
