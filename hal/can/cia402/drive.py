"""What a CiA 402 drive is, read from its EDS: the objects this backend needs and the drive's units.

Units (CiA 402 factor group at its default, position units = encoder increments):

- position: counts per motor radian = 0x608F:1 (encoder increments) / (0x608F:2 (motor revolutions) x 2 pi)
- velocity: counts per second (0x606C, 0x607F), the same counts
- torque: 0x6077 in per mille of the motor rated torque 0x6076 [mN·m]
- software position limits 0x607D:1/2 and max profile velocity 0x607F, where the EDS has them

`load_drive_dictionary(path)` checks the file once; `DriveDictionary.object_dictionary(node_id)` builds a
fresh `canopen.ObjectDictionary` for one node (its $NODEID defaults resolved).
"""

from __future__ import annotations

import functools
import math
import pickle
from dataclasses import dataclass
from pathlib import Path

import canopen
import numpy as np

from hal.can.cia402.errors import EdsError

SHIPPED_EDS = Path(__file__).resolve().parent / "eds" / "reach_stack_servo.eds"
"""The EDS of the mock servo drive, shipped as package data."""

CIA402_PROFILE = 402
CSP_MODE = 8
CSP_SUPPORTED_BIT = 1 << 7  # 0x6502 bit 7: cyclic synchronous position mode

# object -> what the backend uses it for (an EDS without one of them is refused)
REQUIRED_OBJECTS: dict[int, str] = {
    0x1000: "device type (CiA 402 profile)",
    0x1017: "producer heartbeat time",
    0x1400: "RPDO 1 communication",
    0x1600: "RPDO 1 mapping (controlword, target position)",
    0x1800: "TPDO 1 communication",
    0x1A00: "TPDO 1 mapping (statusword, position actual value)",
    0x1801: "TPDO 2 communication",
    0x1A01: "TPDO 2 mapping (velocity actual value)",
    0x6040: "controlword",
    0x6041: "statusword",
    0x6060: "modes of operation",
    0x6061: "modes of operation display",
    0x6064: "position actual value",
    0x606C: "velocity actual value",
    0x607A: "target position",
    0x608F: "position encoder resolution (the drive's counts per revolution)",
}
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


@dataclass(frozen=True)
class DriveUnits:
    """Conversions between drive counts and motor-side SI units, and the drive's own limits.

    counts_per_rad: position (and velocity) counts per motor radian. min/max_position_counts: 0x607D
    (None where the EDS has none). max_velocity_counts_s: 0x607F (None: none). rated_torque_nm: 0x6076.
    """

    counts_per_rad: float
    min_position_counts: int | None = None
    max_position_counts: int | None = None
    max_velocity_counts_s: int | None = None
    rated_torque_nm: float | None = None

    def to_counts(self, motor_rad: np.ndarray) -> np.ndarray:
        """Motor positions [rad] -> int32 counts (rounded, saturated to the int32 range)."""
        counts = np.rint(np.asarray(motor_rad, dtype=np.float64) * self.counts_per_rad)
        return np.clip(counts, INT32_MIN, INT32_MAX).astype(np.int64)

    def to_rad(self, counts: float) -> float:
        """Counts (or counts/s) -> motor rad (or rad/s)."""
        return float(counts) / self.counts_per_rad

    def torque_nm(self, per_mille: float) -> float:
        """0x6077 [per mille of rated torque] -> N·m (0 without a rated torque)."""
        return 0.0 if self.rated_torque_nm is None else per_mille * self.rated_torque_nm / 1000.0

    @property
    def position_range_rad(self) -> tuple[float, float]:
        """The software position limits as motor radians (-inf/inf where none)."""
        lo = -math.inf if self.min_position_counts is None else self.min_position_counts / self.counts_per_rad
        hi = math.inf if self.max_position_counts is None else self.max_position_counts / self.counts_per_rad
        return lo, hi


@dataclass(frozen=True)
class DriveDictionary:
    """A checked EDS file and the units it gives."""

    path: Path
    units: DriveUnits
    has_torque: bool

    def object_dictionary(self, node_id: int) -> canopen.ObjectDictionary:
        """A fresh object dictionary for node `node_id` (one per node: defaults may hold $NODEID).

        The file is parsed once per node id and version on disk (13 ms a parse; unpickling the parsed
        dictionary takes 1 ms), so an arm of six drives and its mock drives do not parse it twelve times per
        connect."""
        stat = self.path.stat()
        return pickle.loads(_parsed_od(str(self.path.resolve()), stat.st_mtime_ns, stat.st_size, node_id))


@functools.lru_cache(maxsize=64)
def _parsed_od(path: str, mtime_ns: int, size: int, node_id: int) -> bytes:
    """The EDS at `path` parsed for `node_id`, pickled by this process (a fresh copy per unpickling); mtime
    and size key the cache to the file's contents."""
    return pickle.dumps(canopen.import_od(path, node_id))


def _default(od: canopen.ObjectDictionary, index: int, subindex: int | None = None) -> int | None:
    obj = od[index] if subindex is None else od[index][subindex]
    value = obj.value if obj.value is not None else obj.default
    return None if value is None else int(value)


def load_drive_dictionary(path: str | Path | None = None) -> DriveDictionary:
    """Read and check an EDS (None: the shipped mock drive's).

    Raises EdsError naming the file and the missing or wrong object when the file cannot be read, lacks an
    object of REQUIRED_OBJECTS, is not a CiA 402 device, does not support cyclic synchronous position mode,
    or has no usable encoder resolution.
    """
    p = Path(path) if path is not None else SHIPPED_EDS
    if not p.is_file():
        raise EdsError(f"EDS file '{p}' does not exist; pass the drive vendor's EDS (or DCF) file")
    try:
        od = canopen.import_od(str(p), 1)
    except Exception as exc:  # the parser raises whatever configparser and int() raise
        raise EdsError(f"EDS file '{p}' cannot be read as an object dictionary: {exc}") from None
    missing = [f"0x{i:04X} ({what})" for i, what in REQUIRED_OBJECTS.items() if i not in od]
    if missing:
        raise EdsError(f"EDS file '{p}' lacks object(s) {', '.join(missing)} that a CiA 402 drive in cyclic "
                       "synchronous position mode needs; use the EDS of a CiA 402 servo drive (or add the "
                       "objects if the drive has them)")
    device_type = _default(od, 0x1000) or 0
    if device_type & 0xFFFF != CIA402_PROFILE:
        raise EdsError(f"EDS file '{p}': device type 0x1000 = 0x{device_type:08X} names profile "
                       f"{device_type & 0xFFFF}, not CiA {CIA402_PROFILE} (drives and motion control); this backend "
                       "drives CiA 402 servo drives only")
    if 0x6502 in od:
        modes = _default(od, 0x6502) or 0
        if not modes & CSP_SUPPORTED_BIT:
            raise EdsError(f"EDS file '{p}': supported drive modes 0x6502 = 0x{modes:08X} lacks cyclic synchronous "
                           "position mode (bit 7); this backend streams CSP setpoints")
    try:
        increments, revolutions = _default(od, 0x608F, 1), _default(od, 0x608F, 2)
    except KeyError:
        increments = revolutions = None
    if not increments or not revolutions or increments <= 0 or revolutions <= 0:
        raise EdsError(f"EDS file '{p}': position encoder resolution 0x608F:1/0x608F:2 = {increments}/{revolutions} "
                       "gives no counts per revolution; set both to positive defaults (e.g. 131072 / 1)")
    limits = (None, None)
    if 0x607D in od:
        limits = (_default(od, 0x607D, 1), _default(od, 0x607D, 2))
    rated = _default(od, 0x6076) if 0x6076 in od else None
    units = DriveUnits(
        counts_per_rad=increments / (revolutions * 2 * math.pi),
        min_position_counts=limits[0], max_position_counts=limits[1],
        max_velocity_counts_s=_default(od, 0x607F) if 0x607F in od else None,
        rated_torque_nm=rated / 1000.0 if rated else None)
    return DriveDictionary(path=p, units=units, has_torque=0x6077 in od)
