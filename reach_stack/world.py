"""The reaching task's world: where the target is, what is known about the end effector, reset and recording.

A `World` is what `ReachEnv` needs besides the arm's front and camera:

- `place_target(target_m)` sets where the target is (in simulation it is drawn there);
- `target_estimate()` is what a controller may know of it (the placed target);
- `ee_position()` / `distance()` are the best values the world has, each typed with `truth`: True where a
  simulator knows them exactly (training sim, the mock CAN plant), False for a model estimate (a real arm:
  forward kinematics of the nominal model, which may be wrong); `true_ee_position()` / `true_distance_m()`
  give only ground truth, None where there is none, for scoring;
- `reset_pose(home)` teleports where the backend can and moves there otherwise;
- `record(width, height)` is a recording view that never reads the policy's camera: a separate render of
  the simulated plant, a second camera on a real arm, or None.

`world_for(opened)` picks the implementation from what the opened arm carries (its plant and plant pose
source), never from the backend's class. Lengths in metres, angles in radians.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hal.arm import ArmFront
from hal.camera import Camera
from hal.open_arm import OpenedArm
from hal.sim.scene import SimScene
from reach_stack.errors import ReachError
from reach_stack.scene_objects import TargetBodies, TargetLooks
from reach_stack.stand_in import TruthReading
from robots.kinematics import Kinematics

SETTLE_HOME_S = 30.0
"""How long a move home may take to settle [s] where the arm cannot teleport."""


@dataclass(frozen=True)
class EePosition:
    """The end-effector position [m], shape (3,); `truth`: ground truth (True) or a model estimate (False)."""

    position_m: np.ndarray
    truth: bool


@dataclass(frozen=True)
class Distance:
    """End effector to target [m]; `truth`: ground truth (True) or a model estimate (False)."""

    metres: float
    truth: bool


class World(Protocol):
    """What the reaching env needs from the world around the arm (module docstring)."""

    def place_target(self, target_m: np.ndarray) -> None: ...

    def target_estimate(self) -> np.ndarray: ...

    def ee_position(self) -> EePosition: ...

    def distance(self) -> Distance: ...

    def true_ee_position(self) -> np.ndarray | None: ...

    def true_distance_m(self) -> float | None: ...

    def reset_pose(self, home_rad: np.ndarray) -> None: ...

    def record(self, width_px: int, height_px: int) -> np.ndarray | None: ...


def _move_and_settle(arm: ArmFront, q_rad: np.ndarray) -> None:
    arm.send_joint_positions(q_rad)
    arm.settle(timeout_s=SETTLE_HOME_S)


class SimWorld:
    """A simulated world: the arm moves in `scene` (the sim backend's own scene), which knows the end effector
    exactly. `teleport`: the backend's (None: resets move the arm home and settle). The task's bodies
    (target, its shadow or stand, tool marker) are added to the scene here: build one world per scene.
    """

    def __init__(self, scene: SimScene, arm: ArmFront, teleport: Callable[[np.ndarray], None] | None = None,
                 looks: TargetLooks | None = None) -> None:
        self.scene = scene
        self.bodies = TargetBodies(scene, looks)
        self._arm = arm
        self._teleport = teleport

    def _synced(self) -> SimScene:
        """The scene posed as the arm is now (the sim arm poses its own scene)."""
        return self.scene

    def place_target(self, target_m: np.ndarray) -> None:
        """Put the target ball (and its shadow or stand) at `target_m` [m]. Raises ReachError for a wrong shape."""
        self.bodies.place(np.asarray(target_m, dtype=float)[None])

    def target_estimate(self) -> np.ndarray:
        """The placed target [m]."""
        return self.bodies.positions_m[0]

    def true_ee_position(self) -> np.ndarray:
        """The simulator's end-effector position [m]."""
        return self._synced().ee_position()

    def true_distance_m(self) -> float:
        """The simulator's end-effector-to-target distance [m]."""
        return self.bodies.distance_to_closest_m(self.true_ee_position())

    def ee_position(self) -> EePosition:
        """Ground truth: the simulator's end-effector position [m]."""
        return EePosition(self.true_ee_position(), truth=True)

    def distance(self) -> Distance:
        """Ground truth: the simulator's distance [m]."""
        return Distance(self.true_distance_m(), truth=True)

    def reset_pose(self, home_rad: np.ndarray) -> None:
        """Teleport the joints to `home_rad` where the backend can, else move there and settle (HalError)."""
        if self._teleport is not None:
            self._teleport(home_rad)
        else:
            _move_and_settle(self._arm, home_rad)

    def record(self, width_px: int, height_px: int) -> np.ndarray:
        """A separate render of the scene, height x width x 3 uint8 RGB (the arm's camera is not read)."""
        return self._synced().render(width_px, height_px)


class PlantWorld(SimWorld):
    """The mock CAN arm's pybullet plant: the motors run their own loop, so the plant is posed from
    `joint_positions()` [rad] before every read; resets teleport where the backend can (`teleport`), else move
    the arm home (a CAN arm)."""

    def __init__(self, plant: SimScene, arm: ArmFront, joint_positions: Callable[[], np.ndarray],
                 teleport: Callable[[np.ndarray], None] | None = None, looks: TargetLooks | None = None) -> None:
        super().__init__(plant, arm, teleport, looks)
        self._joint_positions = joint_positions

    def _synced(self) -> SimScene:
        self.scene.set_joint_positions(self._joint_positions())
        return self.scene


class GroundTruth(Protocol):
    """Truth from outside a real arm's world, for scoring only: a stand-in arm's simulator
    (reach_stack.stand_in.StandInTruth). `read()` raises ReachError when it cannot be read."""

    def read(self) -> TruthReading: ...


class HardwareWorld:
    """A real arm: the target is given by the user; there is no ground truth.

    `ee_position()` / `distance()` come from the nominal model's forward kinematics of the measured joints
    and are flagged `truth=False` (the model may be wrong: that is what kinematic calibration and the learned
    policy are for); `true_*` are None, or with `truth` (a stand-in arm's simulator) its readings, which only
    scoring reads. `recorder`: a second camera for recordings (None: nothing is recorded); the policy's camera
    is never read for them.
    """

    def __init__(self, arm: ArmFront, recorder: Camera | None = None, truth: GroundTruth | None = None) -> None:
        self._arm = arm
        self._kinematics = Kinematics(arm.description)
        self._recorder = recorder
        self._truth = truth
        self._target = np.zeros(3)

    def place_target(self, target_m: np.ndarray) -> None:
        """Remember the target [m] the user gives (nothing is drawn)."""
        self._target = np.asarray(target_m, dtype=float).reshape(3).copy()

    def target_estimate(self) -> np.ndarray:
        """The given target [m]."""
        return self._target.copy()

    def true_ee_position(self) -> np.ndarray | None:
        """The stand-in's true tool position [m]; None without one (a real arm has no ground truth)."""
        return None if self._truth is None else self._truth.read().tool_m

    def true_distance_m(self) -> float | None:
        """The stand-in's true distance to its target [m]; None without one (a real arm has no ground truth)."""
        return None if self._truth is None else self._truth.read().distance_m

    def ee_position(self) -> EePosition:
        """A model estimate: nominal forward kinematics of the measured joints [m] (HalError from the arm)."""
        q = self._arm.read_state().positions_rad
        return EePosition(self._kinematics.fk_position(q), truth=False)

    def distance(self) -> Distance:
        """A model estimate of the distance [m] (see `ee_position`)."""
        return Distance(float(np.linalg.norm(self.ee_position().position_m - self._target)), truth=False)

    def reset_pose(self, home_rad: np.ndarray) -> None:
        """Move the arm to `home_rad` and settle (HalError when it does not)."""
        _move_and_settle(self._arm, home_rad)

    def record(self, width_px: int, height_px: int) -> np.ndarray | None:
        """A frame of the recording camera resized to width x height (None without one; CameraError)."""
        if self._recorder is None:
            return None
        import cv2

        image = self._recorder.read().image
        if image.shape[:2] != (height_px, width_px):
            image = cv2.resize(image, (width_px, height_px), interpolation=cv2.INTER_AREA)
        return image


def world_for(opened: OpenedArm, recorder: Camera | None = None, looks: TargetLooks | None = None,
              truth: GroundTruth | None = None) -> World:
    """The world of an opened arm: `SimWorld` where it moves in its own simulated scene, `PlantWorld` where a
    plant is posed from its motors, `HardwareWorld` where there is no plant (`recorder`: its recording
    camera; `looks`: the simulated task bodies; `truth`: a stand-in arm's, for scoring). Raises ReachError for
    a `truth` beside a plant, which has its own."""
    if truth is not None and opened.plant is not None:
        raise ReachError("a stand-in's truth scores an arm without a simulator of its own; this arm has its plant "
                         "(sim, or --mock): drop the stand-in's truth (--score-truth)")
    if opened.plant is None:
        return HardwareWorld(opened.arm, recorder, truth)
    if opened.plant_pose is None:
        return SimWorld(opened.plant, opened.arm, opened.teleport, looks)
    return PlantWorld(opened.plant, opened.arm, opened.plant_pose, opened.teleport, looks)
