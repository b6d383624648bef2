"""`LoopbackArm`: an ideal arm in memory. Feedback is the last setpoint; nothing moves on its own.

Library code, not a test fake: use it to exercise code that drives a `hal.Arm` without a
simulator or hardware. It runs synchronously: `_advance()` runs one `control_step()`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from hal.arm import Arm, ArmConfig
from hal.camera import Camera
from hal.types import ArmState
from robots.description import RobotDescription


class LoopbackArm(Arm):
    """An ideal driver: the measured state equals the last written setpoint.

    initial_rad: the pose it starts in (default: the description's home pose).
    clock: timestamps of `read_state()` [s] (default time.monotonic).
    """

    def __init__(
        self,
        description: RobotDescription,
        config: ArmConfig | None = None,
        camera: Camera | None = None,
        initial_rad: np.ndarray | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(description, config, camera)
        start = description.home if initial_rad is None else np.asarray(initial_rad, dtype=np.float64)
        if start.shape != (description.n_joints,):
            raise ValueError(f"initial_rad needs {description.n_joints} values, got shape {start.shape}")
        self._positions = start.copy()
        self._velocities = np.zeros(description.n_joints)
        self._clock = clock
        self.writes = 0
        """How many setpoints the front has written (one per control period while moving)."""

    def _driver_connect(self) -> None:
        pass

    def _driver_close(self) -> None:
        pass

    def _driver_stop(self) -> None:
        self._velocities = np.zeros(self.n_joints)  # an ideal drive holds where it is

    def _driver_write(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        self._positions = np.array(positions_rad, dtype=np.float64)
        self._velocities = np.array(velocities_rad_s, dtype=np.float64)
        self.writes += 1

    def _driver_read(self) -> ArmState:
        return ArmState(self._positions.copy(), self._velocities.copy(), self._clock())

    def _advance(self) -> None:
        self.control_step()
