"""Checking a CiA 402 joint map against the bus: hal.can.check's report, from SDO reads (read-only).

`check_cia402_joint_map` reads every mapped node (hal.can.cia402.probe) and reports one `JointCheck` per
joint. A joint fails when its node does not answer, is not a CiA 402 device, lacks cyclic synchronous
position mode (0x6502 bit 7), reports a fault, has another encoder resolution than the EDS (the units
would be wrong), or stands outside the joint limits (or away from home, when asked). A drive in another
mode of operation than CSP gets a note: the arm writes 0x6060 := 8 at connect. Every problem says what
to do; nothing is written to a drive.
"""

from __future__ import annotations

import math

import can
import numpy as np

from hal.can.check import CheckReport, JointCheck, check_position
from hal.can.cia402.drive import CSP_MODE, DriveDictionary, load_drive_dictionary
from hal.can.cia402.joint_map import Cia402Joint, Cia402JointMap
from hal.can.cia402.probe import MODE_TITLES, SDO_RESPONSE_BASE, NodeReading, mode_name, motor_info, read_nodes
from robots.description import RobotDescription

CODEC = "cia402"
REQUIRED_MODE = "csp"


def check_cia402_joint_map(bus: can.BusABC, joint_map: Cia402JointMap, description: RobotDescription,
                           timeout_s: float = 0.05, home_tolerance_rad: float | None = None,
                           dictionary: DriveDictionary | None = None) -> CheckReport:
    """Read `joint_map`'s nodes on `bus` and check each against the map, the EDS and `description`'s limits.

    timeout_s: per SDO read [s]. home_tolerance_rad: also require every joint within this of the home pose
    [rad] (finds swapped node ids when the arm rests at home). dictionary: the drives' EDS (None: the map's).
    Raises CalibrationFileError when the map does not fit the robot, EdsError for a bad EDS, CanBusError
    when the bus refuses a request frame.
    """
    dictionary = dictionary or load_drive_dictionary(joint_map.eds)
    joint_map.check_fits(description, dictionary.units.position_range_rad)
    readings = read_nodes(bus, joint_map.node_ids, timeout_s, detail=True)
    od = dictionary.object_dictionary(joint_map.node_ids[0])
    encoder = (int(od[0x608F][1].default), int(od[0x608F][2].default))
    checks = []
    for index, joint in enumerate(joint_map.joints):
        limits = (float(description.lower[index]), float(description.upper[index]), float(description.home[index]))
        checks.append(_check_joint(joint, readings.get(joint.node_id), joint_map, index, dictionary, encoder,
                                   limits, home_tolerance_rad))
    return CheckReport(description.name, CODEC, REQUIRED_MODE, tuple(checks))


def _check_joint(joint: Cia402Joint, reading: NodeReading | None, joint_map: Cia402JointMap, index: int,
                 dictionary: DriveDictionary, encoder: tuple[int, int], limits: tuple[float, float, float],
                 home_tolerance_rad: float | None) -> JointCheck:
    answers_on = SDO_RESPONSE_BASE + joint.node_id
    if reading is None:
        return JointCheck(joint.joint, joint.node_id, answers_on, None, None, (
            "did not answer an SDO read of device type 0x1000: check its power and wiring, that the bus bitrate "
            "is the drive's, and its node id (`reach-stack can scan --protocol cia402` lists the node ids that "
            "answer; a drive set to another id answers there)",))
    info = motor_info(reading, dictionary.units)
    problems: list[str] = []
    notes: list[str] = []
    if not reading.is_cia402:
        found = "no device type" if reading.device_type is None else (
            f"device type 0x1000 = 0x{reading.device_type:08X} (profile {reading.profile})")
        problems.append(f"is not a CiA 402 drive ({found}): check node_id in the map, or use the drive's id")
        return JointCheck(joint.joint, joint.node_id, answers_on, info, None, tuple(problems))
    if reading.supports_csp is False:
        problems.append(f"does not support cyclic synchronous position mode (supported drive modes 0x6502 = "
                        f"0x{reading.supported_modes:08X}, bit 7 clear); this arm streams CSP setpoints: use a drive "
                        "or firmware with CSP")
    if reading.mode is None:
        notes.append("mode of operation display 0x6061 not readable")
    elif reading.mode not in (0, CSP_MODE):
        name = mode_name(reading.mode)
        notes.append(f"in {MODE_TITLES.get(name, name)} mode ({name}, 0x6061 = {reading.mode}); connect writes "
                     f"0x6060 := {CSP_MODE} ({REQUIRED_MODE}) and refuses the drive if 0x6061 does not follow; stop "
                     "any other master (PLC, vendor tool) that sets the mode")
    if reading.faulted:
        code = "n/a" if reading.error_code is None else f"0x{reading.error_code:04X}"
        problems.append(f"reports FAULT (statusword 0x{reading.statusword:04X}, error code 0x603F = {code}): remove "
                        "the cause (the drive's manual lists the code); `enable()` resets a cleared fault")
    _check_encoder(reading, encoder, dictionary.path.name, problems)
    position = None
    if reading.position_counts is None:
        notes.append("position actual value 0x6064 not readable")
    else:
        motor = np.array([j.zero_offset_rad for j in joint_map.joints])  # only this joint's entry is read back
        motor[index] = dictionary.units.to_rad(reading.position_counts)
        q, _ = joint_map.to_joint(motor, np.zeros_like(motor))
        position = float(q[index])
        if math.isfinite(position):
            check_position(position, limits, home_tolerance_rad, problems)
    return JointCheck(joint.joint, joint.node_id, answers_on, info, position, tuple(problems), tuple(notes))


def _check_encoder(reading: NodeReading, expected: tuple[int, int], eds_name: str, problems: list[str]) -> None:
    if None not in reading.encoder and reading.encoder != expected:
        problems.append(f"position encoder resolution 0x608F = {reading.encoder[0]}/{reading.encoder[1]} "
                        f"(increments/revolutions), the EDS '{eds_name}' says {expected[0]}/{expected[1]} "
                        "(positions would be scaled wrong; connect refuses it): set eds in the map to this drive's "
                        "EDS, or the drive's 0x608F to the EDS's")
