"""Bus bring-up: `can scan` finds the mock motors, `can check` tells a good map from a bad bus, connect refuses
a motor in another control mode."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from hal.arm import ArmConfig
from hal.can.arm import CanArm, CanArmConfig
from hal.can.bus import open_bus
from hal.can.check import check_joint_map
from hal.can.errors import MotorModeError
from hal.can.joint_map import JointMap
from hal.can.mock import MockArm, MockCanArm
from hal.can.scan import MotorInfo, get_prober, list_probers, probers_for, register_prober, scan
from reach_stack.cli import main
from robots.catalogue import get_robot

PUMA = get_robot("puma560")
MIXED = JointMap.default_for(PUMA, ["dm4340", "dm4340", "dm8009", "ak80-9", "ak80-9", "cybergear"])


def _probe(mock: MockArm, fn, *args, **kwargs):
    bus = open_bus("virtual", mock.channel)
    try:
        return fn(bus, *args, **kwargs)
    finally:
        bus.shutdown()


def test_scan_finds_every_mock_motor_with_its_protocol_family_and_mode() -> None:
    with MockArm(PUMA, MIXED, control_modes={3: "pos_vel"}) as mock:
        found = {i.motor_id: i for i in _probe(mock, scan, range(1, 10))}
    assert sorted(found) == [1, 2, 3, 4, 5, 6]
    assert all(i.protocol == "mit" and i.feedback_id == i.motor_id + 0x10 for i in found.values())
    assert [found[i].family for i in (1, 2, 3)] == ["damiao"] * 3
    assert (found[1].control_mode, found[3].control_mode) == ("mit", "pos_vel")
    assert (found[2].model, found[3].model) == ("dm4340", "dm8009")
    assert found[1].firmware == "5013" and found[1].ranges == (12.5, 8.0, 28.0)
    assert found[2].position_rad == pytest.approx(np.pi / 4, abs=1e-3)  # puma home: joint2 at 45 deg
    # CubeMars and CyberGear drives answer MIT frames but do not say their mode or model
    assert all(found[i].family is None and found[i].control_mode is None and found[i].feedback for i in (4, 5, 6))


def test_a_passive_scan_sends_only_register_reads() -> None:
    with MockArm(PUMA, MIXED) as mock:
        found = _probe(mock, scan, range(1, 10), passive_only=True)
        assert sorted(i.motor_id for i in found) == [1, 2, 3]
        assert all(m.commands_received == 0 for m in mock.motors)


def test_check_passes_on_a_good_map() -> None:
    with MockArm(PUMA) as mock:
        report = _probe(mock, check_joint_map, mock.joint_map, PUMA, home_tolerance_rad=np.radians(2))
    assert report.ok, report.problems
    assert [j.position_rad for j in report.joints] == pytest.approx(list(PUMA.home), abs=1e-3)


@pytest.mark.parametrize(("setup", "joint", "says"), [
    (lambda m: m.bus.set_silent(4), "joint4", "did not answer"),
    (lambda m: m.bus.set_control_mode(2, "vel"), "joint2", "is in vel mode, the arm drives it in mit mode"),
    (lambda m: setattr(m.motors[0], "position_rad", np.radians(170)), "joint1", "outside the joint limits"),
])
def test_check_fails_with_what_to_do(setup, joint: str, says: str) -> None:
    with MockArm(PUMA) as mock:
        setup(mock)
        report = _probe(mock, check_joint_map, mock.joint_map, PUMA)
    assert not report.ok
    (failed,) = [j for j in report.joints if not j.ok]
    assert failed.joint == joint and says in failed.problems[0]


def test_check_finds_a_swapped_pair_and_a_wrong_model() -> None:
    jmap = JointMap.default_for(PUMA, ["dm4340", "dm8009", "dm4340", "dm4340", "dm4340", "dm4340"])
    with MockArm(PUMA, jmap) as mock:
        mock.motors[1].feedback_id = 0x13  # motor 2 answers on joint3's feedback id
        report = _probe(mock, check_joint_map, JointMap.default_for(PUMA), PUMA)
    (failed,) = [j for j in report.joints if not j.ok]
    assert failed.joint == "joint2"
    assert any("feedback id 0x013, the map's feedback id of joint 'joint3'" in p for p in failed.problems)
    assert any("PMAX/VMAX/TMAX 12.5/45/54" in p and "dm8009" in p for p in failed.problems)


def test_connect_refuses_a_motor_in_another_mode() -> None:
    arm = MockCanArm(PUMA, ArmConfig(control_rate_hz=250.0), CanArmConfig(feedback_timeout_s=0.5))
    arm.mock.bus.set_control_mode(3, "pos_vel")
    with pytest.raises(MotorModeError, match=r"motor id 3 \(joint 'joint3'\) is in pos_vel mode.*CTRL_MODE"):
        arm.connect()
    assert arm.bus is None and not any(m.enabled for m in arm.mock.motors)
    arm.close()


def test_connect_warns_or_refuses_when_a_motor_does_not_say_its_mode(caplog: pytest.LogCaptureFixture) -> None:
    with MockArm(PUMA) as mock:
        original = mock.bus._on_register_request
        mock.bus._on_register_request = lambda msg: None if msg.data[0] == 2 else original(msg)
        cfg = dict(interface="virtual", channel=mock.channel, feedback_timeout_s=0.5, mode_probe_timeout_s=0.05)
        with pytest.raises(MotorModeError, match="motor id 2.*did not say"):
            CanArm(PUMA, ArmConfig(control_rate_hz=250.0), CanArmConfig(**cfg, mode_check="strict")).connect()
        arm = CanArm(PUMA, ArmConfig(control_rate_hz=250.0), CanArmConfig(**cfg))
        with caplog.at_level(logging.WARNING, logger="hal.can.scan"):
            arm.connect()
        arm.close()
    assert "did not say their control mode" in caplog.text


def test_a_further_prober_plugs_in_by_name() -> None:
    class Fake:
        name, protocol, passive, how_to_switch = "fake", "fake", True, "switch it"

        def reads_mode_of(self, model):
            return True

        def probe(self, bus, ids, timeout_s, detail=True):
            return {i: MotorInfo(i, "fake", ("fake",), control_mode="csp") for i in ids}

    register_prober("fake", Fake, codecs=("fake-codec",), required_mode="csp")
    try:
        assert "fake" in list_probers() and [p.name for p in probers_for("fake-codec")] == ["fake"]
        with MockArm(PUMA) as mock:
            assert [i.control_mode for i in _probe(mock, scan, [1, 2], [get_prober("fake")])] == ["csp", "csp"]
    finally:
        from hal.can import scan as scan_module

        scan_module._PROBERS.pop("fake")
        scan_module.REQUIRED_MODES.pop("fake-codec")


def test_cli_scan_and_check_on_the_mock(capsys) -> None:
    assert main(["can", "scan", "--mock", "--ids", "1-7", "--mock-mode", "3=pos_vel", "--json"]) == 0
    motors = json.loads(capsys.readouterr().out)["motors"]
    assert [(m["motor_id"], m["control_mode"]) for m in motors] == [(1, "mit"), (2, "mit"), (3, "pos_vel"),
                                                                    (4, "mit"), (5, "mit"), (6, "mit")]
    assert main(["can", "check", "--mock"]) == 0
    assert "all 6 motors answer" in capsys.readouterr().out
    assert main(["can", "check", "--mock", "--mock-missing", "5", "--mock-mode", "2=vel", "--mock-swap", "3,4",
                 "--home-tolerance", "5"]) == 1
    out = capsys.readouterr().out
    assert "joint 'joint5' (motor id 5): did not answer" in out and "is in vel mode" in out
    assert "joint 'joint3' (motor id 3)" in out and "swapped ids" in out


def test_cli_check_without_a_map_says_what_to_pass(capsys) -> None:
    assert main(["can", "check"]) == 1
    assert "pass --joint-map FILE" in capsys.readouterr().err
