"""Checking a joint map against the bus: every mapped motor answers, in the right mode, inside its limits.

`check_joint_map` probes the map's motor ids with the probers of its codec (hal.can.scan) and
reports one `JointCheck` per joint. A joint fails when its motor does not answer, answers on
another feedback id, is in another control mode, reports value ranges of another motor model, a
drive error, or a position outside the joint limits (or away from home, when asked). Every
problem says what to do. The MIT probe disables each motor it reaches (drives go limp).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import can
import numpy as np

from hal.can.codec import get_codec
from hal.can.errors import FrameError
from hal.can.joint_map import JointMap, JointMotor
from hal.can.scan import REQUIRED_MODES, MotorInfo, Prober, probers_for, ranges_match, scan
from robots.description import RobotDescription


@dataclass(frozen=True)
class JointCheck:
    """One joint's result: its motor's info (None: no answer), joint position [rad], problems, notes."""

    joint: str
    motor_id: int
    feedback_id: int
    info: MotorInfo | None
    position_rad: float | None
    problems: tuple[str, ...]
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when nothing is wrong with this joint's motor."""
        return not self.problems


@dataclass(frozen=True)
class CheckReport:
    """The checks of every joint of a map, in joint order (codec "cia402": motor ids are CANopen node ids)."""

    robot: str
    codec: str
    required_mode: str | None
    joints: tuple[JointCheck, ...]

    @property
    def ok(self) -> bool:
        """True when every joint passed."""
        return all(j.ok for j in self.joints)

    @property
    def problems(self) -> list[str]:
        """Every problem, each naming its joint and motor id."""
        label = "node" if self.codec == "cia402" else "motor id"
        return [f"joint '{j.joint}' ({label} {j.motor_id}): {p}" for j in self.joints for p in j.problems]


def check_joint_map(bus: can.BusABC, joint_map: JointMap, description: RobotDescription, timeout_s: float = 0.05,
                    home_tolerance_rad: float | None = None, passive_only: bool = False,
                    probers: Sequence[Prober] | None = None) -> CheckReport:
    """Probe `joint_map`'s motors on `bus` and check each against the map and `description`'s limits.

    home_tolerance_rad: also require every joint within this of the robot's home pose [rad] (finds
    swapped ids when the arm rests at home). passive_only: read-only probers only (no positions for
    MIT drives). Raises CalibrationFileError when the map does not fit the robot, CanBusError when
    the bus refuses a probe frame.
    """
    joint_map.check_fits(description)
    chosen = list(probers) if probers is not None else probers_for(joint_map.codec)
    infos = {i.motor_id: i for i in scan(bus, joint_map.motor_ids, chosen, timeout_s, passive_only)}
    required = REQUIRED_MODES.get(joint_map.codec)
    owner_of_feedback = {jm.feedback_id: jm.joint for jm in joint_map.joints}
    checks = []
    for index, jm in enumerate(joint_map.joints):
        lower, upper, home = (float(a[index]) for a in (description.lower, description.upper, description.home))
        checks.append(_check_joint(jm, infos.get(jm.motor_id), joint_map, index, (lower, upper, home), required,
                                   owner_of_feedback, home_tolerance_rad, passive_only))
    return CheckReport(description.name, joint_map.codec, required, tuple(checks))


def _check_joint(jm: JointMotor, info: MotorInfo | None, joint_map: JointMap, index: int,
                 limits: tuple[float, float, float], required: str | None, owner_of_feedback: dict[int, str],
                 home_tolerance_rad: float | None, passive_only: bool) -> JointCheck:
    if info is None:
        return JointCheck(jm.joint, jm.motor_id, jm.feedback_id, None, None, (
            "did not answer: check its power and wiring, that the bus bitrate is the drive's, and the id "
            "(`reach-stack can scan` lists the ids that answer; a drive flashed with another id answers there)",))
    problems: list[str] = []
    notes: list[str] = []
    if info.feedback_id is not None and info.feedback_id != jm.feedback_id:
        other = owner_of_feedback.get(info.feedback_id)
        also = f", the map's feedback id of joint '{other}' (ids swapped?)" if other and other != jm.joint else ""
        problems.append(f"answers on feedback id 0x{info.feedback_id:03X}{also}, the map says 0x{jm.feedback_id:03X}: "
                        "set feedback_id in the map to the drive's (Damiao: its MST_ID), or re-flash the drive")
    if info.control_mode is None:
        notes.append("control mode not readable for this drive family")
    elif required is not None and info.control_mode != required:
        problems.append(f"is in {info.control_mode} mode, the arm drives it in {required} mode (a drive in another "
                        "mode misreads the frames): switch the drive's mode with its maker's tool (Damiao: CTRL_MODE, "
                        "RID 10, = 1) and save")
    model = jm.motor_model
    if info.ranges is not None and not ranges_match(info.ranges, model):
        p, v, t = info.ranges
        fits = f"; the drive matches model(s) {info.model}" if info.model else ""
        problems.append(f"reports PMAX/VMAX/TMAX {p:g}/{v:g}/{t:g}, motor model '{model.name}' in the map has "
                        f"{model.p_max_rad:g}/{model.v_max_rad_s:g}/{model.t_max_nm:g} (frames would be scaled "
                        f"wrong){fits}: set motor_model in the map, or a custom model with the drive's ranges")
    position = _joint_position(info, jm, joint_map, index, problems)
    if position is None and info.feedback is None:
        notes.append("position not read (passive probe)" if passive_only else "position not read")
    if position is not None:
        check_position(position, limits, home_tolerance_rad, problems)
    return JointCheck(jm.joint, jm.motor_id, jm.feedback_id, info, position, tuple(problems), tuple(notes))


def _joint_position(info: MotorInfo, jm: JointMotor, joint_map: JointMap, index: int,
                    problems: list[str]) -> float | None:
    """The joint position [rad] from the motor's MIT answer (decoded with the map's model), or None."""
    if info.feedback is None:
        return None
    try:
        fb = get_codec(joint_map.codec, jm.motor_model).decode_feedback(info.feedback)
    except FrameError as exc:
        problems.append(f"its answer is not feedback of motor model '{jm.motor_model.name}' ({exc}): check "
                        "motor_model in the map")
        return None
    if fb.fault is not None:
        problems.append(f"reports {fb.fault}: clear the drive's error (power-cycle it), then check again")
    motor = np.array([j.zero_offset_rad for j in joint_map.joints])  # the other joints at zero: only index is read
    motor[index] = fb.position_rad
    q, _ = joint_map.to_joint(motor, np.zeros_like(motor))
    return float(q[index])


def check_position(q: float, limits: tuple[float, float, float], home_tolerance_rad: float | None,
                   problems: list[str]) -> None:
    """Append to `problems` when joint position `q` [rad] is outside (lower, upper) of `limits` [rad], or
    further than `home_tolerance_rad` [rad] from their home (None: not checked)."""
    lower, upper, home = limits
    if not lower <= q <= upper:
        problems.append(f"is at {math.degrees(q):.1f} deg, outside the joint limits [{math.degrees(lower):.1f}, "
                        f"{math.degrees(upper):.1f}] deg: with the drive disabled move the joint inside them by hand, "
                        "or fix direction / gear_ratio / zero_offset_rad in the map")
    elif home_tolerance_rad is not None and abs(q - home) > home_tolerance_rad:
        problems.append(f"is at {math.degrees(q):.1f} deg, home is {math.degrees(home):.1f} deg (tolerance "
                        f"{math.degrees(home_tolerance_rad):.1f} deg): the arm is not at home, or this id drives "
                        "another joint (swapped ids in the map)")
