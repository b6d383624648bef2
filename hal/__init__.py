"""hal: one `Arm` interface for simulated and real arms, its ruckig smoothing front and cameras."""

from hal.arm import MOTION_MODES, Arm, ArmConfig, ArmConfigError, BackendFactory, ClampInfo, SettleTimeoutError
from hal.camera import Camera, OpenCVCamera, SimCamera
from hal.errors import (
    ArmFaultError,
    ArmNotActiveError,
    ArmStoppedError,
    CameraError,
    CameraNotFoundError,
    CameraTimeoutError,
    HalError,
    InvalidCommandError,
    NotConnectedError,
    StaleFrameError,
)
from hal.loopback import LoopbackArm
from hal.smoothing import JointSmoother, Setpoint
from hal.types import ArmState, ArmStatus, Frame

__all__ = [
    "MOTION_MODES",
    "Arm",
    "ArmConfig",
    "ArmConfigError",
    "ArmFaultError",
    "ArmNotActiveError",
    "ArmState",
    "ArmStatus",
    "ArmStoppedError",
    "BackendFactory",
    "Camera",
    "CameraError",
    "CameraNotFoundError",
    "CameraTimeoutError",
    "ClampInfo",
    "Frame",
    "HalError",
    "InvalidCommandError",
    "JointSmoother",
    "LoopbackArm",
    "NotConnectedError",
    "OpenCVCamera",
    "SettleTimeoutError",
    "Setpoint",
    "SimCamera",
    "StaleFrameError",
]
