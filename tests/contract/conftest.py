"""Backends the contract suite runs on: add one entry to BACKENDS to enrol a backend.

A factory is `callable(description, config) -> Arm` returning a new, disconnected arm.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest

from hal.arm import Arm, ArmConfig, BackendFactory
from hal.camera import SimCamera
from hal.can.mock import MockCanArm
from hal.loopback import LoopbackArm
from hal.sim.arm import SimArm
from hal.sim.scene import CameraConfig, SceneConfig, SimScene
from robots.catalogue import get_robot
from robots.description import RobotDescription

CONTRACT_ROBOT = "puma560"


def _loopback(description: RobotDescription, config: ArmConfig) -> Arm:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(84, 84, 3), dtype=np.uint8)
    return LoopbackArm(description, config, camera=SimCamera(lambda: image, name="loopback"))


def _sim(description: RobotDescription, config: ArmConfig) -> Arm:
    return SimArm(description, config, SceneConfig(camera=CameraConfig(width_px=84, height_px=84)))


def _can_mock(description: RobotDescription, config: ArmConfig) -> Arm:
    """The whole CAN stack on a virtual bus, its motors driving a pybullet plant that renders the camera."""
    plant = SimScene(description, SceneConfig(camera=CameraConfig(width_px=84, height_px=84)))
    return MockCanArm(description, config, plant=plant)


BACKENDS: dict[str, BackendFactory] = {
    "loopback": _loopback,
    "sim": _sim,
    "can-mock": _can_mock,
}


def _release(arm: Arm) -> None:
    """Close the arm, and the plant of a mock CAN arm (a pybullet client the arm does not own)."""
    arm.close()
    plant = getattr(getattr(arm, "mock", None), "plant", None)
    if plant is not None:
        plant.close()

ArmFactory = Callable[..., Arm]


@pytest.fixture(params=sorted(BACKENDS))
def arm_factory(request: pytest.FixtureRequest) -> Iterator[ArmFactory]:
    """`make(config=None, description=None) -> Arm` for the backend under test; closes what it made."""
    factory = BACKENDS[request.param]
    made: list[Arm] = []

    def make(config: ArmConfig | None = None, description: RobotDescription | None = None) -> Arm:
        arm = factory(description or get_robot(CONTRACT_ROBOT), config or ArmConfig())
        made.append(arm)
        return arm

    yield make
    for arm in made:
        _release(arm)


@pytest.fixture
def arm(arm_factory: ArmFactory) -> Iterator[Arm]:
    """A connected, enabled arm of the backend under test (default config)."""
    with arm_factory() as a:
        yield a
