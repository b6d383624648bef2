"""The mock CiA 402 drives as a servo drive, seen from a plain canopen master (no hal.Arm in between)."""

from __future__ import annotations

import contextlib
import io
import json
import time
from pathlib import Path

import can
import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import BaseNode402

from hal.can.cia402.drive import SHIPPED_EDS, load_drive_dictionary
from hal.can.cia402.mock import (
    FOLLOWING_ERROR_CODE,
    SW_FOLLOWS_COMMAND,
    SW_INTERNAL_LIMIT,
    MockCia402Arm,
)
from hal.sim.scene import CameraConfig, SceneConfig, SimScene
from reach_stack.cli import main
from robots.catalogue import get_robot

ORACLE_PUMA = str(Path(__file__).parent / "policies" / "puma560-oracle.pt")  # tests/policies/README.md

PUMA = get_robot("puma560")


@pytest.fixture
def bench():
    """A started mock arm and a canopen master network with node 1 as a BaseNode402 (SDO access)."""
    mock = MockCia402Arm(PUMA).start()
    network = canopen.Network(can.Bus(interface="virtual", channel=mock.channel))
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    node = BaseNode402(1, canopen.import_od(str(SHIPPED_EDS), 1))
    network.add_node(node)
    yield mock, network, node
    network.disconnect()
    mock.close()


def _statusword_state(node: BaseNode402) -> int:
    return int(node.sdo[0x6041].raw) & 0x6F


def test_the_state_machine_follows_the_controlword(bench):
    mock, _, node = bench
    drive = mock.drive(1)
    assert _statusword_state(node) & 0x4F == 0x40  # switch on disabled
    for controlword, bits, state in ((0x06, 0x21, "READY TO SWITCH ON"), (0x07, 0x23, "SWITCHED ON"),
                                     (0x0F, 0x27, "OPERATION ENABLED"), (0x02, 0x07, "QUICK STOP ACTIVE"),
                                     (0x00, 0x40, "SWITCH ON DISABLED")):
        node.sdo[0x6040].raw = controlword
        assert drive.state == state
        assert _statusword_state(node) & (0x4F if state == "SWITCH ON DISABLED" else 0x6F) == bits, state


def test_a_fault_on_demand_sends_an_emcy_and_a_fault_reset_clears_it(bench, wait_until):
    mock, _, node = bench
    drive = mock.drive(1)
    drive.inject_fault(0x4310)
    assert wait_until(lambda: any(e.code == 0x4310 and e.register & 0x01 for e in node.emcy.log))
    assert int(node.sdo[0x6041].raw) & 0x4F == 0x08 and int(node.sdo[0x603F].raw) == 0x4310
    node.sdo[0x6040].raw = 0x80  # fault reset (rising edge of bit 7)
    assert drive.state == "SWITCH ON DISABLED" and int(node.sdo[0x603F].raw) == 0
    assert wait_until(lambda: any(e.code == 0 for e in node.emcy.log))  # the drive announces the reset


def test_an_unsupported_mode_is_refused_with_an_sdo_abort(bench):
    _, _, node = bench
    with pytest.raises(canopen.SdoAbortedError) as info:
        node.sdo[0x6060].raw = 3  # profile velocity: not in 0x6502
    assert info.value.code == 0x06090030


def test_csp_following_stops_at_the_software_position_limit(bench, wait_until):
    mock, _, node = bench
    drive = mock.drive(1)
    node.sdo[0x6060].raw = 8
    for controlword in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = controlword
    limit = int(node.sdo[0x607D][2].raw)
    node.sdo[0x607A].raw = limit + 100_000  # past the limit
    assert wait_until(lambda: abs(int(node.sdo[0x6064].raw) - limit) <= 1, timeout_s=5.0)
    word = int(node.sdo[0x6041].raw)
    assert word & SW_INTERNAL_LIMIT and word & SW_FOLLOWS_COMMAND
    assert drive.position <= limit


def test_a_following_error_past_the_window_faults_the_drive(bench, wait_until):
    mock, network, node = bench
    node.sdo[0x6065].raw = 100  # following error window [counts]
    node.sdo[0x6066].raw = 0  # time out [ms]
    node.sdo[0x6060].raw = 8
    node.nmt.state = "OPERATIONAL"  # the drive takes its windows on entering OPERATIONAL
    assert wait_until(lambda: mock.drive(1).node.nmt.state == "OPERATIONAL")
    for controlword in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = controlword
    node.sdo[0x607A].raw = int(node.sdo[0x6064].raw) + 50_000  # a jump no drive follows within the window
    network.sync.transmit()
    assert wait_until(lambda: any(e.code == FOLLOWING_ERROR_CODE for e in node.emcy.log))
    assert mock.drive(1).state == "FAULT"


def test_wait_for_syncs_returns_once_the_drives_took_every_sync_sent(bench):
    mock, network, _ = bench
    for _ in range(3):
        network.sync.transmit()
    assert mock.wait_for_syncs(3, timeout_s=2.0)
    started = time.monotonic()
    assert not mock.wait_for_syncs(4, timeout_s=0.1)  # a fourth was never sent
    assert time.monotonic() - started >= 0.1


def test_heartbeat_boot_up_and_nmt_state_are_produced(bench, wait_until):
    mock, network, node = bench
    node.sdo[0x1017].raw = 10  # producer heartbeat time [ms]
    assert node.nmt.wait_for_heartbeat(timeout=1.0) == "PRE-OPERATIONAL"
    node.nmt.state = "OPERATIONAL"
    assert wait_until(lambda: node.nmt.wait_for_heartbeat(timeout=1.0) == "OPERATIONAL")
    mock.drive(1).set_silent()
    with pytest.raises(canopen.nmt.NmtError):
        node.nmt.wait_for_heartbeat(timeout=0.2)


def test_the_mock_renders_its_plant_at_the_drives_positions():
    plant = SimScene(PUMA, SceneConfig(camera=CameraConfig(width_px=48, height_px=48)))
    try:
        with MockCia402Arm(PUMA, plant=plant) as mock:
            np.testing.assert_allclose(mock.joint_positions(), PUMA.home, atol=1e-4)
            with mock.camera as camera:
                frame = camera.read()
            assert frame.image.shape == (48, 48, 3) and frame.image.dtype == np.uint8
    finally:
        plant.close()
    assert load_drive_dictionary().units.counts_per_rad == pytest.approx(131072 / (2 * np.pi))


def test_deploy_drives_the_shipped_policy_through_cia402_mock_drives(tmp_path, quick_target):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["deploy", "--policy", ORACLE_PUMA, "--robot", "puma560", "--backend", "can", "--mock",
                     "--protocol", "cia402", "--oracle-stop", "--episodes", "1", "--record", "0",
                     "--target", *quick_target, "--json", "--out", str(tmp_path)])
    summary = json.loads(out.getvalue().strip().splitlines()[-1])
    assert code == 0 and not summary["faulted"] and summary["episodes"] == 1, (summary, err.getvalue()[-2000:])
    assert summary["backend"] == "can+mock" and summary["distance_source"] == "simulator ground truth"
    ids = {msg.arbitration_id for msg in can.LogReader(summary["can_log"])}
    assert {0x80, 0x201, 0x181, 0x281, 0x701} <= ids  # SYNC, RPDO 1, TPDO 1 and 2, heartbeat: CANopen traffic


def test_deploy_refuses_an_unknown_protocol_before_anything_moves(tmp_path, capsys):
    assert main(["deploy", "--backend", "can", "--mock", "--protocol", "ethercat", "--oracle-stop", "--out",
                 str(tmp_path)]) != 0
    assert "unknown CAN protocol 'ethercat'; choose one of: mit, cia402" in capsys.readouterr().err
