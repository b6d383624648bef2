"""Backends the contract suite runs on: add one entry to BACKENDS to enrol a backend.

A factory is `callable(description, config) -> Arm` returning a new, disconnected arm.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest

from hal.arm import Arm, ArmConfig, BackendFactory
from hal.camera import SimCamera
from hal.can.arm import CanArmConfig
from hal.can.cia402.arm import Cia402ArmConfig
from hal.can.cia402.mock import MOCK_SDO_TIMEOUT_S, MockCia402CanArm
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


# The contract is about the Arm API, not feedback timing: with the production 0.1 s watchdog, a
# loaded 2-core CI machine (xdist workers rendering the plant) once stalled the mock motors' thread
# past it and faulted the arm mid-test. The watchdog has its own tests (tests/test_can_arm.py).
CONTRACT_FEEDBACK_TIMEOUT_S = 0.5


def _can_mock(description: RobotDescription, config: ArmConfig) -> Arm:
    """The whole CAN stack on a virtual bus, its motors driving a pybullet plant that renders the camera."""
    plant = SimScene(description, SceneConfig(camera=CameraConfig(width_px=84, height_px=84)))
    can_config = CanArmConfig(feedback_timeout_s=CONTRACT_FEEDBACK_TIMEOUT_S)
    return MockCanArm(description, config, can_config=can_config, plant=plant)


def _cia402_mock(description: RobotDescription, config: ArmConfig) -> Arm:
    """CiA 402 drives (canopen LocalNodes) on a virtual bus behind the same pybullet plant and camera."""
    plant = SimScene(description, SceneConfig(camera=CameraConfig(width_px=84, height_px=84)))
    cia402_config = Cia402ArmConfig(feedback_timeout_s=CONTRACT_FEEDBACK_TIMEOUT_S,
                                    heartbeat_timeout_s=CONTRACT_FEEDBACK_TIMEOUT_S, sdo_timeout_s=MOCK_SDO_TIMEOUT_S)
    return MockCia402CanArm(description, config, cia402_config=cia402_config, plant=plant)


BACKENDS: dict[str, BackendFactory] = {
    "loopback": _loopback,
    "sim": _sim,
    "can-mock": _can_mock,
    "cia402-mock": _cia402_mock,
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
