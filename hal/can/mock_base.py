"""What the simulated CAN arms (MIT motors, CiA 402 drives) share.

- `Plant`: what a mock arm needs of a simulated plant (e.g. a pybullet scene of the same robot).
- `PlantMock`: base of a mock arm whose camera renders its plant at the actuators' actual joint positions.
- `MockOwner`: mixin of an arm driver that owns its mock arm: connect starts it, close closes it (and the
  plant, when the arm was given one to own).
"""

from __future__ import annotations

import threading
from typing import Protocol, TypeVar

import numpy as np

from hal.camera import ImageWindow, SimCamera
from hal.can.errors import CanError


class Plant(Protocol):
    """What a mock arm needs of a simulated plant (e.g. a pybullet scene of the same robot)."""

    def set_joint_positions(self, q_rad: np.ndarray) -> None: ...

    def render(self, width_px: int | None = None, height_px: int | None = None,
               window: ImageWindow | None = None) -> np.ndarray: ...


_M = TypeVar("_M", bound="PlantMock")


class PlantMock:
    """Base of a mock arm: a context manager (start/close) whose `camera` renders `plant`.

    The subclass sets `plant`, `_plant_lock` and `_camera = None`, and gives `start`, `close` and
    `joint_positions`; `camera_name` names its SimCamera.
    """

    camera_name = "mock"
    plant: Plant | None
    _plant_lock: threading.Lock
    _camera: SimCamera | None
    _rendered_q: np.ndarray | None = None  # the pose of the last render [rad]

    def start(self: _M) -> _M:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def joint_positions(self) -> np.ndarray:
        """Actual joint positions [rad] of the actuators."""
        raise NotImplementedError

    def __enter__(self: _M) -> _M:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def camera(self) -> SimCamera | None:
        """A SimCamera rendering the plant at the actual joint positions (None without a plant)."""
        if self.plant is not None and self._camera is None:
            self._camera = SimCamera(self.render, name=self.camera_name, render_window=self.render_window)
        return self._camera

    def render(self) -> np.ndarray:
        """Pose the plant at the actual joint positions and render it (H x W x 3 uint8).

        Raises CanError without a plant.
        """
        if self.plant is None:
            raise CanError(f"this {type(self).__name__} has no plant; pass plant=... to render a camera")
        q = self.joint_positions()
        with self._plant_lock:
            self.plant.set_joint_positions(q)
            self._rendered_q = q
            return self.plant.render()

    def render_window(self, window: ImageWindow) -> np.ndarray:
        """`window` of the plant's camera view at the pose of the last `render` (the same capture: the motors
        may have moved since), rendered at the frame's size. Raises CanError without a plant."""
        if self.plant is None:
            raise CanError(f"this {type(self).__name__} has no plant; pass plant=... to render a camera")
        with self._plant_lock:
            q = self._rendered_q
            self.plant.set_joint_positions(self.joint_positions() if q is None else q)
            return self.plant.render(window=window)


class _OwnedMock(Protocol):
    plant: Plant | None

    def start(self) -> object: ...

    def close(self) -> None: ...


class MockOwner:
    """Mixin, listed before the arm driver class, of an arm that owns `mock` (set before connecting).

    `_driver_connect` starts the mock, then connects (closing the mock again if that raises);
    `_driver_close` closes the connection, then the mock, then the plant when `_owns_plant`.
    """

    mock: _OwnedMock
    _owns_plant: bool  # True: close() closes the plant too (it was made for this arm)

    def _before_mock_close(self) -> None:
        """Runs after the arm's connection closed, before the mock closes (nothing by default)."""

    def _driver_connect(self) -> None:
        self.mock.start()
        try:
            super()._driver_connect()  # type: ignore[misc]
        except BaseException:
            self.mock.close()
            raise

    def _driver_close(self) -> None:
        try:
            super()._driver_close()  # type: ignore[misc]
        finally:
            self._before_mock_close()
            self.mock.close()
            plant = self.mock.plant
            if self._owns_plant and plant is not None and hasattr(plant, "close"):
                plant.close()
