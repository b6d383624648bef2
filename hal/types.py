"""Plain value types shared by every HAL backend."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


class ArmStatus(enum.Enum):
    """Lifecycle: DISCONNECTED -> (connect) INACTIVE -> (enable) ACTIVE; any -> FAULT."""

    DISCONNECTED = "disconnected"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"


@dataclass(frozen=True)
class ArmState:
    """Measured joint state: positions [rad], velocities [rad/s], monotonic timestamp [s]."""

    positions_rad: np.ndarray
    velocities_rad_s: np.ndarray
    timestamp_s: float


@dataclass(frozen=True)
class Frame:
    """One camera image (H x W x 3, uint8, RGB) and its capture time [s, time.monotonic()]."""

    image: np.ndarray
    timestamp_s: float
