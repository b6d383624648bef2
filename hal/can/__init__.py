"""The CAN-bus backend of the HAL: python-can buses, protocol codecs, joint maps, simulated motors.

- `CanArm` / `CanArmConfig` (hal.can.arm): a hal.Arm whose joints are motors on a CAN bus.
- codecs (hal.can.codec, hal.can.mit): the MIT actuator protocol; a registry by name.
- motor models (hal.can.motor_models): value ranges of Damiao, CubeMars AK, CyberGear drives.
- `JointMap` (hal.can.joint_map): per-joint motor ids, direction, gear, zero; a calibration file.
- simulated hardware (hal.can.mock): `MockMotor`, `MockMotorBus`, `MockArm`, `MockCanArm`.
"""

from hal.can.arm import CanArm, CanArmConfig, CanArmStats
from hal.can.bus import open_bus
from hal.can.codec import Codec, Feedback, MotorCommand, Special, get_codec, list_codecs, register_codec
from hal.can.joint_map import JointMap, JointMotor
from hal.can.mock import FrameFuzzer, MockArm, MockCanArm, MockMotor, MockMotorBus, MockMotorConfig
from hal.can.motor_models import MotorModel, get_model, list_models, load_models_file, register_model

__all__ = [
    "CanArm", "CanArmConfig", "CanArmStats", "Codec", "Feedback", "FrameFuzzer", "JointMap", "JointMotor",
    "MockArm", "MockCanArm", "MockMotor", "MockMotorBus", "MockMotorConfig", "MotorCommand", "MotorModel",
    "Special", "get_codec", "get_model", "list_codecs", "list_models", "load_models_file", "open_bus",
    "register_codec", "register_model",
]
