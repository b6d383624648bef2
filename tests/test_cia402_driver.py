"""The CiA 402 backend (hal.can.cia402.Cia402Arm) against mock drives (canopen LocalNodes) on a virtual bus.

Timing assertions carry wide margins: the machine is a loaded 2-core box.
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hal.can.cia402.arm import CW_DISABLE_VOLTAGE, Cia402Arm, Cia402ArmConfig, state_of
from hal.can.cia402.drive import SHIPPED_EDS, DriveDictionary, load_drive_dictionary
from hal.can.cia402.errors import DriveFaultError, DriveStateError, EdsError, SdoAbortError
from hal.can.cia402.joint_map import Cia402JointMap
from hal.can.cia402.mock import MOCK_SDO_TIMEOUT_S, MockCia402Arm, MockCia402CanArm
from hal.can.errors import CalibrationFileError, CanConfigError, MotorNotAnsweringError
from hal.errors import ArmSpecError
from hal.open_arm import ArmSpec, open_arm
from hal.types import ArmStatus
from robots.catalogue import get_robot

PUMA = get_robot("puma560")
LOOSE = 0.5  # feedback / heartbeat timeouts where a test is not about them [s]


def _config(**overrides) -> Cia402ArmConfig:
    values = {"feedback_timeout_s": LOOSE, "heartbeat_timeout_s": LOOSE, "sdo_timeout_s": MOCK_SDO_TIMEOUT_S,
              **overrides}
    return Cia402ArmConfig(**values)


def _eds_variant(tmp_path: Path, name: str, edit) -> Path:
    text = edit(SHIPPED_EDS.read_text())
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture
def arm():
    a = MockCia402CanArm(PUMA, cia402_config=_config())
    yield a
    a.close()


# ---------------------------------------------------------------------- state machine
def test_connect_configures_the_drives_and_enable_walks_them_to_operation_enabled(arm, wait_until):
    arm.connect()
    drives = arm.mock.drives.values()
    assert all(d.node.nmt.state == "OPERATIONAL" and d.mode == 8 for d in drives)
    assert all(d.state == "SWITCH ON DISABLED" for d in drives)  # connected, not enabled
    assert all(int(d.node.sdo[0x1017].raw) == 20 for d in drives)  # heartbeat producer written by SDO
    arm.enable()
    assert all(d.state == "OPERATION ENABLED" for d in drives)
    assert all(state_of(arm.node(i).statusword) == "OPERATION ENABLED" for i in range(arm.n_joints))
    arm.disable()
    assert wait_until(lambda: all(d.state == "SWITCH ON DISABLED" for d in drives))


def test_a_drive_fault_faults_the_arm_and_enable_resets_it_once_the_cause_is_gone(arm, wait_until):
    arm.connect()
    arm.enable()
    drive = arm.mock.drive(2)
    drive.inject_fault(0x4310, persistent=True)
    assert wait_until(lambda: arm.status is ArmStatus.FAULT)
    assert "node 2" in arm.fault_reason and "0x4310" in arm.fault_reason
    assert wait_until(lambda: all(d.state != "OPERATION ENABLED" for d in arm.mock.drives.values()))  # stopped
    arm.reset_fault()
    with pytest.raises(DriveFaultError, match=r"node 2 \(joint 'joint2'\) error code 0x603F = 0x4310"):
        arm.enable()  # the fault reset (controlword bit 7) does not clear a fault whose cause remains
    assert arm.status is ArmStatus.INACTIVE and drive.state == "FAULT"
    drive.clear_fault()
    arm.enable()
    assert arm.status is ArmStatus.ACTIVE and drive.state == "OPERATION ENABLED" and drive.error_code == 0


def test_an_emcy_faults_the_arm_naming_the_node_code_and_meaning(arm, wait_until):
    arm.connect()
    arm.enable()
    arm.mock.drive(5).inject_fault(0x8611)
    assert wait_until(lambda: arm.status is ArmStatus.FAULT)
    assert re.search(r"node 5 .*EMCY 0x8611 \(Monitoring", arm.fault_reason), arm.fault_reason
    assert arm.stats.emcy_received >= 1
    arm.reset_fault()
    arm.enable()  # a fault whose cause is gone: the fault reset clears it
    assert arm.mock.drive(5).state == "OPERATION ENABLED"


# ---------------------------------------------------------------------- cyclic synchronous position
def test_the_drives_follow_the_streamed_setpoints_at_each_sync(arm):
    arm.connect()
    arm.enable()
    start = arm.read_state().positions_rad
    syncs = arm.mock.drive(1).syncs
    goal = start + np.radians([6.0, -5.0, 4.0, 3.0, -3.0, 2.0])
    arm.send_joint_positions(goal)
    state = arm.settle(timeout_s=5.0)
    np.testing.assert_allclose(state.positions_rad, goal, atol=arm.config.settle_tolerance_rad)
    np.testing.assert_allclose(arm.mock.joint_positions(), goal, atol=2e-3)  # the drives are really there
    assert arm.mock.drive(1).syncs > syncs and arm.stats.commands_sent > 0
    counts = arm.units.to_counts(goal)
    assert abs(arm.mock.drive(1).target - counts[0]) <= 1  # the last setpoint, in drive counts


def test_each_period_sends_one_rpdo_per_drive_then_one_sync(arm):
    """A period's frames on the bus: RPDO 1 (controlword, target) once per drive, then the SYNC; a second
    RPDO per drive would double the bus load and carry the previous period's target."""
    arm.connect()
    arm.enable()
    sniffer = can.Bus(interface="virtual", channel=arm.mock.channel)
    try:
        arm.send_joint_delta(np.radians([1.0, -1.0, 1.0, 1.0, -1.0, 1.0]))
        ids = []
        while len(ids) < 600 and (msg := sniffer.recv(0.5)) is not None:
            ids.append(msg.arbitration_id)
    finally:
        sniffer.shutdown()
    rpdo1 = {0x200 + jm.node_id for jm in arm.joint_map.joints}
    syncs = [i for i, cob in enumerate(ids) if cob == 0x80]
    assert len(syncs) > 20, f"too few SYNCs seen: {len(syncs)}"
    for a, b in zip(syncs[:-1], syncs[1:], strict=True):
        between = sorted(cob for cob in ids[a + 1:b] if cob in rpdo1)
        assert between == sorted(rpdo1), f"RPDOs between two SYNCs: {[hex(c) for c in between]}"


def test_a_joint_commanded_beyond_its_limit_is_clamped_by_the_front(arm):
    arm.connect()
    arm.enable()
    q = arm.read_state().positions_rad.copy()
    q[0] = arm.upper_rad[0] + 1.0
    goal = arm.send_joint_positions(q)
    assert goal[0] == arm.upper_rad[0] and arm.last_clamp.limit_clamped == (0,)
    arm.settle(timeout_s=10.0)
    limit_counts = arm.upper_rad[0] * arm.units.counts_per_rad
    assert arm.mock.drive(1).target <= limit_counts + 1  # no setpoint past the limit reached the drive


# ---------------------------------------------------------------------- heartbeat consumer
def test_a_lost_heartbeat_faults_the_arm_and_stops_the_drives_within_the_consumer_time(wait_until):
    """Heartbeat consumer 0.1 s, period 4 ms: the stop controlword leaves within 0.1 s + one period (+ margin)."""
    consumer_s = 0.1
    a = MockCia402CanArm(PUMA, cia402_config=_config(heartbeat_timeout_s=consumer_s, feedback_timeout_s=2.0))
    try:
        a.connect()
        a.enable()
        listener = can.Bus(interface="virtual", channel=a.can_config.channel)
        stop_frames: list[float] = []
        lost_at: list[float] = []

        def watch() -> None:  # the first RPDO 1 to node 1 with the disable-voltage controlword after the loss
            while not stop_frames:
                msg = listener.recv(timeout=0.5)
                if msg is None:
                    return
                if lost_at and msg.arbitration_id == 0x201 and int.from_bytes(msg.data[:2], "little") == 0:
                    stop_frames.append(msg.timestamp)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        lost_at.append(time.time())
        a.mock.drive(3).set_silent()
        assert wait_until(lambda: a.status is ArmStatus.FAULT, timeout_s=2.0)
        watcher.join(timeout=2.0)
        listener.shutdown()
        assert "heartbeat" in a.fault_reason and "[3]" in a.fault_reason
        assert stop_frames, "no stop controlword on the bus"
        # the last heartbeat came up to one heartbeat period before the loss; generous margin for a loaded CI box
        assert stop_frames[0] - lost_at[0] < consumer_s + a.config.dt_s + 0.25
        assert wait_until(lambda: a.mock.drive(1).state == "SWITCH ON DISABLED")
    finally:
        a.close()


# ---------------------------------------------------------------------- SDO aborts and bad input
def test_an_sdo_abort_is_surfaced_with_its_code_and_meaning(arm):
    arm.connect()
    with pytest.raises(SdoAbortError, match=r"node 1 \(joint 'joint1'\).*0x2FFF:00.*0x06020000: Object does not "
                                            r"exist") as info:
        arm.read_sdo(0, 0x2FFF)
    assert info.value.code == 0x06020000 and info.value.meaning == "Object does not exist"
    assert info.value.node_id == 1 and info.value.index == 0x2FFF


def test_a_drive_that_refuses_csp_mode_aborts_the_connect_naming_node_and_object(tmp_path):
    # the mock drive's own dictionary says profile position only (the master's EDS claims CSP)
    pp_only = _eds_variant(tmp_path, "pp_only.eds", lambda t: re.sub(
        r"(\[6502\]\n(?:.*\n)*?DefaultValue=)0x00000080", r"\g<1>0x00000001", t))
    no_csp = DriveDictionary(pp_only, load_drive_dictionary().units, has_torque=True)
    with pytest.raises(EdsError, match="lacks cyclic synchronous position mode"):
        load_drive_dictionary(pp_only)  # as the master's EDS it is refused up front
    with MockCia402Arm(PUMA, dictionary=no_csp) as mock:
        arm = Cia402Arm(PUMA, cia402_config=_config(interface="virtual", channel=mock.channel))
        with pytest.raises(SdoAbortError, match=r"node 1 .*0x6060:00 \(Modes of operation\).*0x06090030"):
            arm.connect()
        assert arm.status is ArmStatus.DISCONNECTED


def test_a_drive_whose_units_differ_from_the_eds_is_refused(tmp_path):
    other = load_drive_dictionary(_eds_variant(tmp_path, "16bit.eds",
                                               lambda t: t.replace("DefaultValue=131072", "DefaultValue=65536")))
    with MockCia402Arm(PUMA, dictionary=other) as mock:
        arm = Cia402Arm(PUMA, cia402_config=_config(interface="virtual", channel=mock.channel))
        with pytest.raises(EdsError, match=r"node 1 .*0x608F:1 = 65536 differs from the EDS"):
            arm.connect()


def test_an_eds_that_lacks_a_needed_object_is_refused_naming_file_and_object(tmp_path):
    def drop_6064(text: str) -> str:
        text = re.sub(r"\[6064\]\n(?:[^\[].*\n)*", "", text)
        return text.replace("=0x6064\n", "=0x6065\n", 1)  # the list entry (0x6065 listed twice is harmless)

    path = _eds_variant(tmp_path, "no_6064.eds", drop_6064)
    with pytest.raises(EdsError, match=r"no_6064.eds' lacks object\(s\) 0x6064 \(position actual value\)"):
        load_drive_dictionary(path)
    with pytest.raises(EdsError, match="does not exist"):
        load_drive_dictionary(tmp_path / "missing.eds")


def test_an_eds_of_another_profile_is_refused(tmp_path):
    path = _eds_variant(tmp_path, "io.eds", lambda t: t.replace("DefaultValue=0x00020192", "DefaultValue=0x00000191"))
    with pytest.raises(EdsError, match="names profile 401, not CiA 402"):
        load_drive_dictionary(path)


def test_object_dictionaries_are_per_node_independent_and_follow_an_edited_eds(tmp_path):
    path = _eds_variant(tmp_path, "drive.eds", lambda t: t)
    dictionary = load_drive_dictionary(path)
    one, again, two = (dictionary.object_dictionary(n) for n in (1, 1, 2))
    assert one[0x1014].default == 0x81 and two[0x1014].default == 0x82  # $NODEID+0x80 per node
    one[0x1017].default = 123
    assert again[0x1017].default == 0 and dictionary.object_dictionary(1)[0x1017].default == 0  # copies
    path.write_text(path.read_text().replace("[1017]\nParameterName=Producer heartbeat time\nObjectType=0x7\n"
                                             "DataType=0x0006\nAccessType=rw\nDefaultValue=0",
                                             "[1017]\nParameterName=Producer heartbeat time\nObjectType=0x7\n"
                                             "DataType=0x0006\nAccessType=rw\nDefaultValue=250"))
    assert dictionary.object_dictionary(1)[0x1017].default == 250  # the file on disk, not a stale parse


@pytest.mark.parametrize(("overrides", "absent", "dropped", "says"), [
    ({"sdo_timeout_s": 0.1}, {4}, None, r"node 4 \(joint 'joint4'\) did not answer the SDO upload of 0x1000:00 "
                                        r"\(Device type\) in 2 request\(s\) of 0.1 s each.*node id in the joint map"),
    ({"sdo_timeout_s": 0.2, "sdo_attempts": 1}, set(), 3,  # one lost request, and no second attempt
     r"node 3 \(joint 'joint3'\) did not answer the SDO upload of 0x1000:00 \(Device type\) in 1 request\(s\) "
     r"of 0.2 s each"),
])
def test_a_node_that_does_not_answer_fails_the_connect_naming_it(overrides, absent, dropped, says):
    arm = MockCia402CanArm(PUMA, cia402_config=_config(**overrides), absent=absent)
    if dropped is not None:
        arm.mock.drive(dropped).sdo_requests_to_drop = 1
    try:
        with pytest.raises(MotorNotAnsweringError, match=says):
            arm.connect()
        assert arm.status is ArmStatus.DISCONNECTED
    finally:
        arm.close()


def test_a_lost_sdo_request_is_sent_again_and_the_connect_goes_on():
    arm = MockCia402CanArm(PUMA, cia402_config=_config(sdo_timeout_s=0.2))
    arm.mock.drive(3).sdo_requests_to_drop = 1
    try:
        arm.connect()
        assert arm.status is ArmStatus.INACTIVE
        assert arm.mock.drive(3).sdo_requests_to_drop == 0
    finally:
        arm.close()


@pytest.mark.parametrize("attempts", [0, -1, 1.5, True])
def test_sdo_attempts_must_be_a_whole_number_of_at_least_one(attempts):
    with pytest.raises(CanConfigError, match="sdo_attempts must be a whole number of at least 1"):
        Cia402ArmConfig(sdo_attempts=attempts)


def test_a_node_that_never_leaves_pre_operational_fails_the_connect():
    arm = MockCia402CanArm(PUMA, cia402_config=_config(connect_timeout_s=0.3))
    arm.mock.drive(2).stuck_pre_operational = True
    try:
        with pytest.raises(DriveStateError, match=r"node 2 \(joint 'joint2'\) in PRE-OPERATIONAL: never left for "
                                                  "OPERATIONAL"):
            arm.connect()
        assert all(d.state == "SWITCH ON DISABLED" for d in arm.mock.drives.values())  # nothing was enabled
    finally:
        arm.close()


def test_the_drives_are_switched_off_and_the_bus_released_on_close(arm):
    arm.connect()
    arm.enable()
    arm.close()
    drives = arm.mock.drives.values()
    assert arm.network is None
    assert all(d.controlword == CW_DISABLE_VOLTAGE and d.state == "SWITCH ON DISABLED" for d in drives)


# ---------------------------------------------------------------------- joint map and ArmSpec
def test_the_joint_map_file_round_trips_and_refuses_bad_entries(tmp_path):
    jmap = Cia402JointMap.default_for(PUMA, first_node_id=10)
    loaded = Cia402JointMap.load(jmap.save(tmp_path / "map.json"))
    assert loaded == jmap and loaded.node_ids == tuple(range(10, 16))
    data = jmap.to_dict()
    data["joints"][1]["node_id"] = 200
    with pytest.raises(CalibrationFileError, match=r"joint 'joint2': node_id 200 must be in 1..127"):
        Cia402JointMap.from_dict(data)
    data["protocol"] = "mit"
    with pytest.raises(CalibrationFileError, match="is not 'cia402'"):
        Cia402JointMap.from_dict(data)
    with pytest.raises(CalibrationFileError, match="does not exist"):
        Cia402JointMap.load(tmp_path / "nope.json")


@pytest.mark.parametrize(("spec", "message"), [
    ({"backend": "can", "mock": True, "protocol": "canopen"}, "unknown CAN protocol 'canopen'; choose one of: mit, "
                                                             "cia402"),
    ({"backend": "sim", "protocol": "cia402"}, "backend 'sim' does not use it"),
    ({"backend": "can", "mock": True, "protocol": "cia402", "codec": "damiao"}, "drop codec"),
])
def test_arm_spec_refuses_a_bad_protocol(spec, message):
    with pytest.raises(ArmSpecError, match=re.escape(message)):
        ArmSpec(**spec)


def test_open_arm_opens_a_mock_cia402_arm_with_its_plant():
    opened = open_arm(PUMA, ArmSpec(backend="can", mock=True, protocol="cia402"))
    try:
        assert isinstance(opened.can_config, Cia402ArmConfig) and opened.plant is not None
        np.testing.assert_allclose(opened.plant_pose(), PUMA.home, atol=1e-4)
        assert opened.arm.camera.read().image.ndim == 3
    finally:
        opened.close()
    with pytest.raises(ArmSpecError, match="node ids"):
        open_arm(PUMA, ArmSpec(backend="can", protocol="cia402", interface="virtual"))
