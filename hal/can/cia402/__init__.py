"""CiA 402 servo drives over CANopen (the `canopen` library), behind the hal.Arm front.

- `Cia402Arm` / `Cia402ArmConfig` (hal.can.cia402.arm): NMT, SDO configuration, PDO mapping, SYNC-driven
  cyclic synchronous position mode, the CiA 402 state machine, heartbeat consumer, EMCY.
- drive description (hal.can.cia402.drive): the objects needed and the units, from an EDS file.
- `Cia402JointMap` (hal.can.cia402.joint_map): node id, direction, gear, zero per joint; a calibration file.
- simulated drives (hal.can.cia402.mock): `MockCia402Drive`, `MockCia402Arm`, `MockCia402CanArm`.
"""

from hal.can.cia402.arm import Cia402Arm, Cia402ArmConfig, Cia402ArmStats
from hal.can.cia402.drive import SHIPPED_EDS, DriveDictionary, DriveUnits, load_drive_dictionary
from hal.can.cia402.errors import DriveFaultError, DriveStateError, EdsError, SdoAbortError
from hal.can.cia402.joint_map import Cia402Joint, Cia402JointMap

__all__ = [
    "SHIPPED_EDS", "Cia402Arm", "Cia402ArmConfig", "Cia402ArmStats", "Cia402Joint", "Cia402JointMap",
    "DriveDictionary", "DriveFaultError", "DriveStateError", "DriveUnits", "EdsError", "SdoAbortError",
    "load_drive_dictionary",
]
