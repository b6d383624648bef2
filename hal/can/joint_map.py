"""Per-joint motor map (which motor drives which joint, and how), stored as a calibration file.

Joint and motor side are related by

    motor_rad   = direction * gear_ratio * joint_rad + zero_offset_rad
    motor_rad_s = direction * gear_ratio * joint_rad_s
    joint_nm    = direction * gear_ratio * motor_nm          (ideal gearbox)

File format (JSON, `schema_version` 1)::

    {"schema_version": 1, "robot": "puma560", "codec": "mit",
     "joints": [{"joint": "j1", "motor_id": 1, "feedback_id": 17, "motor_model": "dm4340",
                 "direction": 1, "gear_ratio": 1.0, "zero_offset_rad": 0.0}, ...],
     "motor_models": [{...}]}          # optional: extra models, see hal.can.motor_models

Entries are bound to the robot's joints by name: `check_fits` refuses a map whose names are
unknown, missing, duplicated or in another order than the robot's (the message shows both
orders), so a swapped pair of entries can never send one joint's trajectory to another's motor.
Every entry names its `feedback_id` (no default: a guess would bind the wrong frames).

Validated on load (schema version, robot name, joint count, unique ids, finite values);
written atomically (temporary file + os.replace) so a crash never leaves half a file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hal.can.codec import get_codec
from hal.can.errors import CalibrationFileError, CanError
from hal.can.motor_models import MotorModel, get_model, model_from_dict, model_to_dict
from hal.can.transmission import Transmission, check_gearing
from robots.description import RobotDescription
from robots.files import atomic_write_text

SCHEMA_VERSION = 1
MAX_STANDARD_ID = 0x7FF
_JOINT_KEYS = (
    "joint",
    "motor_id",
    "feedback_id",
    "motor_model",
    "direction",
    "gear_ratio",
    "zero_offset_rad",
)


@dataclass(frozen=True)
class JointMotor:
    """One joint's motor: CAN ids, model, direction (+1/-1), gear ratio (motor/joint), zero offset [rad]."""

    joint: str
    motor_id: int
    feedback_id: int
    motor_model: MotorModel
    direction: int = 1
    gear_ratio: float = 1.0
    zero_offset_rad: float = 0.0


@dataclass(frozen=True)
class JointMap(Transmission):
    """The motors of one robot, in joint order, and the codec they speak."""

    robot: str
    codec: str
    joints: tuple[JointMotor, ...]

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def n_joints(self) -> int:
        """Number of joints (= motors)."""
        return len(self.joints)

    @property
    def motor_ids(self) -> tuple[int, ...]:
        """Command CAN ids in joint order."""
        return tuple(j.motor_id for j in self.joints)

    def check_fits(self, description: RobotDescription) -> None:
        """Raise CalibrationFileError unless this map belongs to `description` (robot name; one entry per
        joint, named and ordered as its joints) and its joint range maps inside each motor's position
        range (else commands near a limit would be clamped)."""
        if self.robot != description.name:
            raise CalibrationFileError(
                f"calibration is for robot '{self.robot}', the arm is '{description.name}'; "
                "use the calibration file of this robot"
            )
        if self.n_joints != description.n_joints:
            raise CalibrationFileError(
                f"calibration has {self.n_joints} joints, robot "
                f"'{description.name}' has {description.n_joints}"
            )
        self._check_names(description)
        for jm, a, b in zip(self.joints, *self.motor_limits_rad(description), strict=True):
            m = jm.motor_model
            if a < m.p_min_rad or b > m.p_max_rad:
                raise CalibrationFileError(
                    f"joint '{jm.joint}': its limits map to motor positions [{a:.3f}, {b:.3f}] rad, outside "
                    f"motor model '{m.name}' range [{m.p_min_rad}, {m.p_max_rad}] rad; lower the gear ratio, "
                    "adjust zero_offset_rad or raise the drive's PMAX (a custom motor model)"
                )

    def _check_names(self, description: RobotDescription) -> None:
        """Raise CalibrationFileError unless the entries name the robot's joints once each, in its order."""
        names = [j.joint for j in self.joints]
        expected = list(description.joint_names)
        if names == expected:
            return
        unknown = [n for n in names if n not in expected]
        missing = [n for n in expected if n not in names]
        duplicated = sorted({n for n in names if names.count(n) > 1})
        problems = []
        if unknown:
            problems.append(f"unknown joint(s) {unknown}")
        if missing:
            problems.append(f"missing joint(s) {missing}")
        if duplicated:
            problems.append(f"joint(s) {duplicated} listed more than once")
        if not problems:
            problems.append("the entries are in another order than the robot's joints")
        raise CalibrationFileError(
            f"calibration for '{description.name}': {'; '.join(problems)}. The file lists {names}, the robot's "
            f"joints are {expected}; give one entry per joint, named and ordered as the robot's (each entry's "
            "motor ids go with its name)"
        )

    # --- files --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping (schema `SCHEMA_VERSION`); custom models are written inline."""
        models = {j.motor_model.name: j.motor_model for j in self.joints}
        return {
            "schema_version": SCHEMA_VERSION,
            "robot": self.robot,
            "codec": self.codec,
            "joints": [
                {
                    "joint": j.joint,
                    "motor_id": j.motor_id,
                    "feedback_id": j.feedback_id,
                    "motor_model": j.motor_model.name,
                    "direction": j.direction,
                    "gear_ratio": j.gear_ratio,
                    "zero_offset_rad": j.zero_offset_rad,
                }
                for j in self.joints
            ],
            "motor_models": [model_to_dict(m) for m in models.values()],
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = "calibration") -> JointMap:
        """Parse and validate a mapping; raises CalibrationFileError naming the bad entry."""
        if not isinstance(data, Mapping):
            raise CalibrationFileError(f"{where}: expected a JSON object, got {type(data).__name__}")
        version = data.get("schema_version")
        if version != SCHEMA_VERSION:
            raise CalibrationFileError(
                f"{where}: schema_version {version!r} is not supported (expected {SCHEMA_VERSION}); "
                "re-create the file with this version of reach-stack"
            )
        for key in ("robot", "codec", "joints"):
            if key not in data:
                raise CalibrationFileError(f"{where}: missing key '{key}'")
        if not isinstance(data["robot"], str) or not data["robot"]:
            raise CalibrationFileError(f"{where}: 'robot' must be a non-empty robot name")
        try:
            extra = {m.name: m for m in map(model_from_dict, data.get("motor_models") or [])}
        except CanError as exc:
            raise CalibrationFileError(f"{where}: {exc}") from None
        if not isinstance(data["joints"], list) or not data["joints"]:
            raise CalibrationFileError(f"{where}: 'joints' must be a non-empty list, one entry per joint")
        joints = tuple(_joint_from_dict(entry, i, extra, where) for i, entry in enumerate(data["joints"]))
        try:
            return cls(robot=data["robot"], codec=str(data["codec"]), joints=joints)
        except CalibrationFileError as exc:
            raise CalibrationFileError(f"{where}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> JointMap:
        """Read and validate a calibration file. Raises CalibrationFileError (missing, not JSON, invalid)."""
        p = Path(path)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise CalibrationFileError(
                f"calibration file '{p}' does not exist; write one with JointMap.save "
                "(JointMap.default_for(robot) is a starting point)"
            ) from None
        except OSError as exc:
            raise CalibrationFileError(f"calibration file '{p}' cannot be read: {exc}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationFileError(f"calibration file '{p}' is not valid JSON: {exc}") from None
        return cls.from_dict(data, where=f"calibration file '{p}'")

    def save(self, path: str | Path) -> Path:
        """Write atomically (same-directory temporary file, fsync, os.replace); returns the path."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def default_for(
        cls,
        description: RobotDescription,
        motor_model: str | Sequence[str] = "dm4340",
        first_id: int = 1,
        feedback_id_offset: int = 0x10,
        codec: str = "mit",
    ) -> JointMap:
        """A map with motors `first_id`.. in joint order, feedback ids = motor id + offset (Damiao's
        convention), direction +1, gear 1, zero offset 0: the mock arm's map, a start for a real one."""
        names = [motor_model] * description.n_joints if isinstance(motor_model, str) else list(motor_model)
        if len(names) != description.n_joints:
            raise CalibrationFileError(
                f"{len(names)} motor models given for {description.n_joints} joints of '{description.name}'"
            )
        joints = tuple(
            JointMotor(
                joint=name,
                motor_id=first_id + i,
                feedback_id=first_id + i + feedback_id_offset,
                motor_model=get_model(model),
            )
            for i, (name, model) in enumerate(zip(description.joint_names, names, strict=True))
        )
        return cls(robot=description.name, codec=codec, joints=joints)


def _joint_from_dict(entry: Any, index: int, extra: Mapping[str, MotorModel], where: str) -> JointMotor:
    label = f"{where}: joints[{index}]"
    if not isinstance(entry, Mapping):
        raise CalibrationFileError(f"{label} must be an object with keys {list(_JOINT_KEYS)}")
    missing = [k for k in ("joint", "motor_id", "motor_model") if k not in entry]
    unknown = sorted(set(entry) - set(_JOINT_KEYS))
    if not missing and not unknown and "feedback_id" not in entry:
        raise CalibrationFileError(
            f"{label} (joint '{entry['joint']}', motor id {entry['motor_id']!r}): missing 'feedback_id', the CAN "
            "id this motor's feedback arrives on; add it (Damiao drives: their MST_ID, usually motor_id + 0x10)"
        )
    if missing or unknown:
        raise CalibrationFileError(
            f"{label}: missing keys {missing}, unknown keys {unknown}; valid keys: {list(_JOINT_KEYS)}"
        )
    try:
        model = get_model(str(entry["motor_model"]), extra)
    except CanError as exc:
        raise CalibrationFileError(f"{label}: {exc}") from None
    ints = {k: entry.get(k, 1) for k in ("motor_id", "feedback_id", "direction")}
    floats = {k: entry.get(k, 1.0 if k == "gear_ratio" else 0.0) for k in ("gear_ratio", "zero_offset_rad")}
    for key, value in ints.items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise CalibrationFileError(f"{label}: '{key}' must be an integer, got {value!r}")
    for key, value in floats.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise CalibrationFileError(f"{label}: '{key}' must be a finite number, got {value!r}")
    return JointMotor(
        joint=str(entry["joint"]),
        motor_model=model,
        gear_ratio=float(floats["gear_ratio"]),
        zero_offset_rad=float(floats["zero_offset_rad"]),
        **ints,
    )


def _validate(jmap: JointMap) -> None:
    """Raise CalibrationFileError for out-of-range, duplicate or conflicting values."""
    for j in jmap.joints:
        if not 1 <= j.motor_id <= MAX_STANDARD_ID:
            raise CalibrationFileError(
                f"joint '{j.joint}': motor_id {j.motor_id} must be in 1..{MAX_STANDARD_ID}"
            )
        if not 0 <= j.feedback_id <= MAX_STANDARD_ID:
            raise CalibrationFileError(
                f"joint '{j.joint}': feedback_id {j.feedback_id} must be in 0..{MAX_STANDARD_ID}"
            )
        check_gearing(j)
    names = [j.joint for j in jmap.joints]
    ids = list(jmap.motor_ids)
    for label, values in (("joint names", names), ("motor ids", ids)):
        dupes = sorted({v for v in values if values.count(v) > 1}, key=str)
        if dupes:
            raise CalibrationFileError(f"duplicate {label}: {dupes}; each joint needs its own")
    try:
        codecs = [get_codec(jmap.codec, j.motor_model) for j in jmap.joints]
    except CanError as exc:
        raise CalibrationFileError(str(exc)) from None
    keys = [
        (j.feedback_id, c.feedback_motor_id(j.motor_id)) for j, c in zip(jmap.joints, codecs, strict=True)
    ]
    clash = sorted({k for k in keys if keys.count(k) > 1})
    if clash:
        raise CalibrationFileError(
            f"feedback (id, motor id in frame) pairs {clash} are shared by several joints; their feedback "
            "could not be told apart (give each motor its own feedback_id)"
        )
    crossed = sorted(set(ids) & {j.feedback_id for j in jmap.joints})
    if crossed:
        raise CalibrationFileError(f"ids {crossed} are used both as a command id and a feedback id")
