"""The IK/FK fallback controller: reach a target position with Pinocchio IK, through the hal.Arm front.

The goal comes from damped-least-squares IK (`robots.kinematics.Kinematics`) on a model of the arm —
the nominal description, or the calibrated one (`calibration.kinematic.calibrated_description`).
Each tick is a joint delta no larger than the arm's step cap towards the IK goal, applied through the
SAME interface the learned policy uses (`send_joint_delta`, then `settle()`), so the front's limits,
clamping and ruckig smoothing apply unchanged. `command(arm, target)` decides one tick and moves nothing
(the supervisor's unit: the episode loop applies it); `step(arm, target)` decides and applies one tick;
`reach(arm, target)` runs steps until done.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hal.arm import ArmFront
from policies.command import ArmView
from policies.errors import ConfigError
from robots.description import RobotDescription
from robots.kinematics import IKResult, Kinematics

# A goal this close to the IK solution in every joint counts as arrived [rad].
GOAL_REACHED_RAD = 1e-9


@dataclass(frozen=True)
class FallbackConfig:
    """success_tolerance_m: the model's end effector within this of the target counts as reached.
    ik_tolerance_m / ik_max_iter / ik_restarts: IK settings. replan_distance_m: re-solve the IK when
    the target moved more than this. joints: joints the IK moves (None: the description's policy
    joints). settle_timeout_s: per-tick settle limit (arm time). seed: IK restart seed."""

    success_tolerance_m: float = 0.01
    ik_tolerance_m: float = 1e-4
    ik_max_iter: int = 100
    ik_restarts: int = 10
    replan_distance_m: float = 0.005
    joints: tuple[int, ...] | None = None
    settle_timeout_s: float = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("success_tolerance_m", "ik_tolerance_m", "replan_distance_m", "settle_timeout_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"FallbackConfig.{name} must be positive, got {value}")
        if self.ik_max_iter < 1 or self.ik_restarts < 0:
            raise ConfigError("FallbackConfig.ik_max_iter must be >= 1 and ik_restarts >= 0")


@dataclass(frozen=True)
class FallbackStep:
    """One tick: the joint delta applied [rad], whether the IK goal is reached (done), whether the
    reach succeeded (IK converged and the model's ee within the tolerance), the IK residual [m] and
    the model's ee-to-target distance at the measured joints [m]."""

    applied_rad: np.ndarray
    done: bool
    success: bool
    residual_m: float
    distance_m: float


@dataclass(frozen=True)
class FallbackCommand:
    """One tick decided, nothing sent: the joint delta to send [rad] (capped to the arm's step cap), whether
    the IK goal is reached once it is applied (done; also when the arm applied nothing of the last delta),
    whether the IK converged, its residual [m] and the model's ee-to-target distance at the measured joints
    before the move [m]."""

    delta_rad: np.ndarray
    done: bool
    ik_success: bool
    residual_m: float
    distance_m: float


class IKFallback:
    """Reach targets with IK on `description` (the arm's nominal or calibrated model)."""

    def __init__(self, description: RobotDescription, config: FallbackConfig | None = None) -> None:
        self.description = description
        self.config = config or FallbackConfig()
        self.kinematics = Kinematics(description)
        joints = self.config.joints if self.config.joints is not None else description.policy_joints
        self.joints: tuple[int, ...] = tuple(joints)
        self._plan: IKResult | None = None
        self._plan_target: np.ndarray | None = None
        self._sent_from: np.ndarray | None = None  # the goal a nonzero delta of `command` was sent from

    def reset(self) -> None:
        """Forget the current plan (a new episode or target)."""
        self._plan, self._plan_target, self._sent_from = None, None, None

    def distance_m(self, q_rad: Sequence[float] | np.ndarray, target_m: np.ndarray) -> float:
        """The model's ee-to-target distance [m] at joints `q_rad`."""
        q = np.clip(np.asarray(q_rad, dtype=np.float64), self.description.lower, self.description.upper)
        return float(np.linalg.norm(self.kinematics.fk_position(q) - np.asarray(target_m, dtype=np.float64)))

    def plan(self, target_m: np.ndarray, q_from_rad: np.ndarray) -> IKResult:
        """IK for `target_m` [m] starting from `q_from_rad` (clipped into the limits); kept as the plan."""
        cfg = self.config
        q0 = np.clip(np.asarray(q_from_rad, dtype=np.float64), self.description.lower, self.description.upper)
        result = self.kinematics.ik(target_m, q0=q0, joints=self.joints, tol_m=cfg.ik_tolerance_m,
                                    max_iter=cfg.ik_max_iter, restarts=cfg.ik_restarts, seed=cfg.seed)
        self._plan, self._plan_target = result, np.asarray(target_m, dtype=np.float64).copy()
        return result

    def _check_arm(self, arm: ArmView) -> None:
        if arm.n_joints != self.description.n_joints:
            raise ConfigError(
                f"fallback model '{self.description.name}' has {self.description.n_joints} joints, the arm "
                f"'{arm.description.name}' {arm.n_joints}: give the fallback the arm's (calibrated) model"
            )

    def _planned(self, arm: ArmView, target: np.ndarray) -> IKResult:
        """The plan for `target`, re-solved from the arm's goal when there is none or the target moved."""
        moved = self._plan_target is None or np.linalg.norm(target - self._plan_target) > self.config.replan_distance_m
        return self.plan(target, arm.goal_rad) if moved or self._plan is None else self._plan

    def command(self, arm: ArmView, target_m: Sequence[float] | np.ndarray) -> FallbackCommand:
        """Decide one tick towards `target_m` [m]: (re)plan if needed, the capped joint delta; sends nothing.

        Done when the delta reaches the IK goal, when there is nothing left to send, or when the arm applied
        nothing of the last delta (a limit holds it). Raises ConfigError for a model that does not match the
        arm, robots TargetError for a bad target.
        """
        self._check_arm(arm)
        target = np.asarray(target_m, dtype=np.float64)
        goal = arm.goal_rad
        plan = self._planned(arm, target)
        cap = arm.config.max_step_rad
        delta = np.clip(plan.q - goal, -cap, cap)
        stuck = self._sent_from is not None and np.array_equal(goal, self._sent_from)
        if stuck:
            delta = np.zeros_like(delta)
        self._sent_from = goal if np.any(delta) else None
        done = bool(stuck or not np.any(delta) or np.max(np.abs(plan.q - goal - delta)) <= GOAL_REACHED_RAD)
        distance = self.distance_m(arm.read_state().positions_rad, target)
        return FallbackCommand(delta, done, bool(plan.success), plan.residual_m, distance)

    def step(self, arm: ArmFront, target_m: Sequence[float] | np.ndarray) -> FallbackStep:
        """One tick towards `target_m` [m]: (re)plan if needed, send one capped joint delta, settle.

        Raises ConfigError for a model that does not match the arm, robots TargetError for a bad
        target, and the hal errors of `send_joint_delta` / `settle` (e.g. ArmFaultError).
        """
        self._check_arm(arm)
        target = np.asarray(target_m, dtype=np.float64)
        goal = arm.goal_rad
        plan = self._planned(arm, target)
        cap = arm.config.max_step_rad
        applied = arm.send_joint_delta(np.clip(plan.q - goal, -cap, cap))
        state = arm.settle(timeout_s=self.config.settle_timeout_s)
        done = bool(np.max(np.abs(plan.q - arm.goal_rad)) <= GOAL_REACHED_RAD or not np.any(applied))
        distance = self.distance_m(state.positions_rad, target)
        success = bool(done and plan.success and distance <= self.config.success_tolerance_m)
        return FallbackStep(np.asarray(applied), done, success, plan.residual_m, distance)

    def reach(self, arm: ArmFront, target_m: Sequence[float] | np.ndarray, max_ticks: int = 200) -> FallbackStep:
        """Tick until the goal is reached (or `max_ticks`); returns the last step (see `success`)."""
        last = self.step(arm, target_m)
        for _ in range(max_ticks - 1):
            if last.done:
                break
            last = self.step(arm, target_m)
        return last
