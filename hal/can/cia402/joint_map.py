"""Which CiA 402 drive (node id) moves which joint, and how: a calibration file like the MIT joint map's.

    motor_rad = direction * gear_ratio * joint_rad + zero_offset_rad      (drive counts: hal.can.cia402.drive)

File format (JSON, `schema_version` 1)::

    {"schema_version": 1, "robot": "puma560", "protocol": "cia402", "eds": "drive.eds",
     "joints": [{"joint": "joint1", "node_id": 1, "direction": 1, "gear_ratio": 1.0, "zero_offset_rad": 0.0},
                ...]}

`eds` is optional (default: the shipped mock drive's EDS); a relative path is taken from the file's folder.
Entries are bound to the robot's joints by name and order, as in hal.can.joint_map.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hal.can.errors import CalibrationFileError
from hal.can.transmission import Transmission, check_gearing
from robots.description import RobotDescription
from robots.files import atomic_write_text

SCHEMA_VERSION = 1
PROTOCOL = "cia402"
MAX_NODE_ID = 127
_KEYS = ("joint", "node_id", "direction", "gear_ratio", "zero_offset_rad")


def file_protocol(path: str | Path) -> str:
    """"cia402" when the JSON file at `path` says `"protocol": "cia402"`, else "mit" (an MIT joint map, or a
    file that cannot be read: hal.can.joint_map's loader then says what is wrong with it)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return "mit"
    return PROTOCOL if isinstance(data, Mapping) and data.get("protocol") == PROTOCOL else "mit"


@dataclass(frozen=True)
class Cia402Joint:
    """One joint's drive: CANopen node id (1..127), direction (+1/-1), gear ratio (motor/joint), zero [rad]."""

    joint: str
    node_id: int
    direction: int = 1
    gear_ratio: float = 1.0
    zero_offset_rad: float = 0.0


@dataclass(frozen=True)
class Cia402JointMap(Transmission):
    """The drives of one robot in joint order, and the EDS they are described by (None: the shipped one)."""

    robot: str
    joints: tuple[Cia402Joint, ...]
    eds: Path | None = None

    def __post_init__(self) -> None:
        for j in self.joints:
            if isinstance(j.node_id, bool) or not isinstance(j.node_id, int) or not 1 <= j.node_id <= MAX_NODE_ID:
                raise CalibrationFileError(f"joint '{j.joint}': node_id {j.node_id!r} must be in 1..{MAX_NODE_ID}")
            check_gearing(j)
        ids = list(self.node_ids)
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise CalibrationFileError(f"duplicate node ids {dupes}; each joint needs its own drive")

    @property
    def n_joints(self) -> int:
        """Number of joints (= drives)."""
        return len(self.joints)

    @property
    def node_ids(self) -> tuple[int, ...]:
        """CANopen node ids in joint order."""
        return tuple(j.node_id for j in self.joints)

    def check_fits(self, description: RobotDescription, motor_range_rad: tuple[float, float]) -> None:
        """Raise CalibrationFileError unless the map names the robot's joints in order and the joint limits map
        inside the drives' software position limits `motor_range_rad` [rad]."""
        if self.robot != description.name:
            raise CalibrationFileError(f"CiA 402 joint map is for robot '{self.robot}', the arm is "
                                       f"'{description.name}'; use the joint map of this robot")
        names, expected = [j.joint for j in self.joints], list(description.joint_names)
        if names != expected:
            raise CalibrationFileError(f"CiA 402 joint map for '{description.name}' lists joints {names}, the robot's "
                                       f"are {expected}; give one entry per joint, named and ordered as the robot's")
        for j, a, b in zip(self.joints, *self.motor_limits_rad(description), strict=True):
            if a < motor_range_rad[0] or b > motor_range_rad[1]:
                raise CalibrationFileError(
                    f"joint '{j.joint}' (node {j.node_id}): its limits map to motor positions [{a:.3f}, {b:.3f}] rad, "
                    f"outside the drive's software position limits 0x607D [{motor_range_rad[0]:.3f}, "
                    f"{motor_range_rad[1]:.3f}] rad; adjust zero_offset_rad or gear_ratio, or widen 0x607D")

    # --- files ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping (schema `SCHEMA_VERSION`)."""
        data: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "robot": self.robot, "protocol": PROTOCOL}
        if self.eds is not None:
            data["eds"] = str(self.eds)
        data["joints"] = [{k: getattr(j, k) for k in _KEYS} for j in self.joints]
        return data

    @classmethod
    def from_dict(cls, data: Any, where: str = "CiA 402 joint map", base: Path | None = None) -> Cia402JointMap:
        """Parse and validate; raises CalibrationFileError naming the bad entry. `base`: folder of relative eds."""
        if not isinstance(data, Mapping):
            raise CalibrationFileError(f"{where}: expected a JSON object, got {type(data).__name__}")
        if data.get("schema_version") != SCHEMA_VERSION:
            raise CalibrationFileError(f"{where}: schema_version {data.get('schema_version')!r} is not supported "
                                       f"(expected {SCHEMA_VERSION})")
        if data.get("protocol") != PROTOCOL:
            raise CalibrationFileError(f"{where}: protocol {data.get('protocol')!r} is not '{PROTOCOL}'; an MIT joint "
                                       "map (motor_id, feedback_id, motor_model) is read by hal.can.joint_map")
        if not isinstance(data.get("robot"), str) or not isinstance(data.get("joints"), list) or not data["joints"]:
            raise CalibrationFileError(f"{where}: needs 'robot' (a name) and 'joints' (a non-empty list)")
        joints = []
        for i, entry in enumerate(data["joints"]):
            if not isinstance(entry, Mapping) or "joint" not in entry or "node_id" not in entry:
                raise CalibrationFileError(f"{where}: joints[{i}] needs 'joint' and 'node_id' (keys: {list(_KEYS)})")
            unknown = sorted(set(entry) - set(_KEYS))
            if unknown:
                raise CalibrationFileError(f"{where}: joints[{i}] has unknown keys {unknown}; valid: {list(_KEYS)}")
            joints.append(Cia402Joint(str(entry["joint"]), entry["node_id"], entry.get("direction", 1),
                                      float(entry.get("gear_ratio", 1.0)), float(entry.get("zero_offset_rad", 0.0))))
        eds = data.get("eds")
        eds_path = None if eds is None else (Path(eds) if base is None or Path(eds).is_absolute() else base / eds)
        try:
            return cls(robot=data["robot"], joints=tuple(joints), eds=eds_path)
        except CalibrationFileError as exc:
            raise CalibrationFileError(f"{where}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> Cia402JointMap:
        """Read and validate a file. Raises CalibrationFileError (missing, not JSON, invalid)."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise CalibrationFileError(f"CiA 402 joint map '{p}' does not exist; write one with "
                                       "Cia402JointMap.default_for(robot).save(path) and edit the node ids") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationFileError(f"CiA 402 joint map '{p}' cannot be read: {exc}") from None
        return cls.from_dict(data, where=f"CiA 402 joint map '{p}'", base=p.parent)

    def save(self, path: str | Path) -> Path:
        """Write atomically; returns the path."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def default_for(cls, description: RobotDescription, first_node_id: int = 1) -> Cia402JointMap:
        """Node ids `first_node_id`.. in joint order, direction +1, gear 1, zero 0, the shipped EDS: the mock's."""
        return cls(description.name, tuple(Cia402Joint(name, first_node_id + i)
                                           for i, name in enumerate(description.joint_names)))
