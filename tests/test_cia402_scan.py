"""CiA 402 bring-up: the cia402 prober finds the mock drives by SDO reads (read-only), `can check` checks a CiA 402
joint map (missing node, fault, limits, swapped ids, another mode), and the CLI picks the protocol from the map."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hal.can.bus import open_bus
from hal.can.cia402.check import check_cia402_joint_map
from hal.can.cia402.drive import load_drive_dictionary
from hal.can.cia402.joint_map import Cia402JointMap, file_protocol
from hal.can.cia402.mock import MockCia402Arm
from hal.can.cia402.probe import Cia402Prober, mode_name, mode_value, read_nodes
from hal.can.scan import REQUIRED_MODES, list_probers, probers_for, scan
from reach_stack.cli import main
from robots.catalogue import get_robot

PUMA = get_robot("puma560")
UNITS = load_drive_dictionary().units


def _on_bus(mock: MockCia402Arm, fn, *args, **kwargs):
    bus = open_bus("virtual", mock.channel)
    try:
        return fn(bus, *args, **kwargs)
    finally:
        bus.shutdown()


def test_the_cia402_prober_is_registered_for_cia402_maps() -> None:
    assert "cia402" in list_probers() and REQUIRED_MODES["cia402"] == "csp"
    (prober,) = probers_for("cia402")
    assert isinstance(prober, Cia402Prober) and prober.passive and prober.protocol == "cia402"


def test_scan_finds_the_mock_drives_with_their_mode_name_and_versions() -> None:
    with MockCia402Arm(PUMA, absent=[4]) as mock:
        mock.drive(3).mode = mode_value("pp")
        found = {i.motor_id: i for i in _on_bus(mock, scan, range(1, 10), [Cia402Prober(UNITS)])}
    assert sorted(found) == [1, 2, 3, 5, 6]
    assert all(i.protocol == "cia402" and i.family == "servo drive" for i in found.values())
    assert (found[1].control_mode, found[3].control_mode) == ("none", "pp")
    assert (found[1].model, found[1].hardware, found[1].firmware) == ("reach-stack mock servo", "1.0", "1.0.0")
    assert found[2].feedback_id == 0x582
    assert found[2].position_rad == pytest.approx(np.pi / 4, abs=1e-4)  # puma home: joint2 at 45 deg


def test_probing_changes_no_drive() -> None:
    with MockCia402Arm(PUMA) as mock:
        readings = _on_bus(mock, read_nodes, [1, 2, 200], 0.05)  # 200 is no CANopen node id: skipped
        assert sorted(readings) == [1, 2] and readings[1].is_cia402 and readings[1].supports_csp
        assert all(d.state == "SWITCH ON DISABLED" and d.mode == 0 and d.node.nmt.state == "PRE-OPERATIONAL"
                   for d in mock.drives.values())


def test_mode_names_round_trip() -> None:
    assert [mode_name(v) for v in (8, 1, -2)] == ["csp", "pp", "mfr-2"]
    assert mode_value("csp") == 8 and mode_value("9") == 9
    with pytest.raises(ValueError, match="unknown CiA 402 mode 'fast'"):
        mode_value("fast")


def test_check_passes_on_a_good_map_and_notes_another_mode() -> None:
    with MockCia402Arm(PUMA) as mock:
        mock.drive(2).mode = mode_value("pv")
        report = _on_bus(mock, check_cia402_joint_map, mock.joint_map, PUMA, home_tolerance_rad=np.radians(2))
    assert report.ok, report.problems
    assert [j.position_rad for j in report.joints] == pytest.approx(list(PUMA.home), abs=1e-4)
    assert any("profile velocity mode" in n and "0x6060 := 8" in n for n in report.joints[1].notes)


@pytest.mark.parametrize(("setup", "joint", "says"), [
    (lambda m: m.drive(4).set_silent(), "joint4", "did not answer an SDO read"),
    (lambda m: m.drive(2).inject_fault(0x4310), "joint2", "reports FAULT (statusword 0x"),
    (lambda m: setattr(m.drive(1), "position", np.radians(170) * UNITS.counts_per_rad), "joint1",
     "outside the joint limits"),
])
def test_check_fails_with_what_to_do(setup, joint: str, says: str) -> None:
    with MockCia402Arm(PUMA) as mock:
        setup(mock)
        report = _on_bus(mock, check_cia402_joint_map, mock.joint_map, PUMA)
    (failed,) = [j for j in report.joints if not j.ok]
    assert failed.joint == joint and says in failed.problems[0]
    assert report.problems[0].startswith(f"joint '{joint}' (node ")


def test_check_reports_the_fault_code() -> None:
    with MockCia402Arm(PUMA) as mock:
        mock.drive(2).inject_fault(0x4310)
        report = _on_bus(mock, check_cia402_joint_map, mock.joint_map, PUMA)
    assert "error code 0x603F = 0x4310" in report.joints[1].problems[0]


def test_cli_scan_and_check_on_mock_drives(capsys) -> None:
    assert main(["can", "scan", "--mock", "--protocol", "cia402", "--ids", "1-8", "--mock-mode", "3=pp",
                 "--json"]) == 0
    motors = json.loads(capsys.readouterr().out)["motors"]
    assert [(m["motor_id"], m["control_mode"]) for m in motors] == [(1, "none"), (2, "none"), (3, "pp"),
                                                                    (4, "none"), (5, "none"), (6, "none")]
    assert main(["can", "check", "--mock", "--protocol", "cia402"]) == 0
    assert "all 6 drives answer" in capsys.readouterr().out
    assert main(["can", "check", "--mock", "--protocol", "cia402", "--mock-missing", "5", "--mock-swap", "3,4",
                 "--home-tolerance", "5"]) == 1
    out = capsys.readouterr().out
    assert "joint 'joint5' (node 5): did not answer" in out
    assert "joint 'joint3' (node 3)" in out and "swapped ids" in out


def test_cli_check_takes_a_cia402_map_file_on_a_bus(tmp_path, capsys) -> None:
    path = Cia402JointMap.default_for(PUMA).save(tmp_path / "arm.json")
    assert file_protocol(path) == "cia402"
    with MockCia402Arm(PUMA) as mock:
        assert main(["can", "check", "--joint-map", str(path), "--interface", "virtual", "--channel",
                     mock.channel]) == 0
        assert "all 6 drives answer" in capsys.readouterr().out
        assert main(["can", "check", "--joint-map", str(path), "--protocol", "mit", "--interface", "virtual",
                     "--channel", mock.channel]) == 1
        assert "is a cia402 map" in capsys.readouterr().err


def test_cli_refuses_fd_for_cia402(capsys) -> None:
    assert main(["can", "scan", "--mock", "--protocol", "cia402", "--fd"]) == 1
    assert "classic CANopen" in capsys.readouterr().err
