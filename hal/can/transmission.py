"""The joint-to-motor transmission every CAN joint map uses (MIT motors, CiA 402 drives):

    motor_rad = direction * gear_ratio * joint_rad + zero_offset_rad
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from hal.can.errors import CalibrationFileError
from robots.description import RobotDescription


class Geared(Protocol):
    """One joint's entry: its name, direction (+1/-1), gear ratio (motor/joint) and zero offset [rad]."""

    @property
    def joint(self) -> str: ...

    @property
    def direction(self) -> int: ...

    @property
    def gear_ratio(self) -> float: ...

    @property
    def zero_offset_rad(self) -> float: ...


def check_gearing(j: Geared) -> None:
    """Raise CalibrationFileError unless direction is +1/-1, gear_ratio positive and zero_offset_rad finite."""
    if j.direction not in (1, -1):
        raise CalibrationFileError(f"joint '{j.joint}': direction must be 1 or -1, got {j.direction!r}")
    if not (math.isfinite(j.gear_ratio) and j.gear_ratio > 0):
        raise CalibrationFileError(f"joint '{j.joint}': gear_ratio must be a positive number, got {j.gear_ratio!r}")
    if not math.isfinite(j.zero_offset_rad):
        raise CalibrationFileError(f"joint '{j.joint}': zero_offset_rad must be finite")


class Transmission:
    """Mixin of a joint map whose `joints` are Geared entries in joint order."""

    joints: Sequence[Geared]

    def _scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        scale = np.array([j.direction * j.gear_ratio for j in self.joints], dtype=np.float64)
        offset = np.array([j.zero_offset_rad for j in self.joints], dtype=np.float64)
        return scale, offset

    def to_motor(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions [rad] and velocities [rad/s] -> motor positions and velocities."""
        scale, offset = self._scale_offset()
        return scale * np.asarray(positions_rad) + offset, scale * np.asarray(velocities_rad_s)

    def to_joint(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motor positions [rad] and velocities [rad/s] -> joint positions and velocities."""
        scale, offset = self._scale_offset()
        return (np.asarray(positions_rad) - offset) / scale, np.asarray(velocities_rad_s) / scale

    def motor_limits_rad(self, description: RobotDescription) -> tuple[np.ndarray, np.ndarray]:
        """The motor positions [rad] the robot's joint limits map to: (lowest, highest) per joint."""
        zeros = np.zeros(len(self.joints))
        lo, _ = self.to_motor(description.lower, zeros)
        hi, _ = self.to_motor(description.upper, zeros)
        return np.minimum(lo, hi), np.maximum(lo, hi)
