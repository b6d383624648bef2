"""Kinematics on Pinocchio: end-effector pose and position, frame Jacobian, position IK.

The model is built from the robot's URDF (the generated one for a DH robot, the user's file
otherwise), so it is the very arm pybullet simulates. Joint vectors are in the description's
joint order, radians; other joints of a user's URDF stay at Pinocchio's neutral position.
IK is damped least squares on a position target, after Pinocchio's examples/inverse-kinematics.py,
with every iterate clipped into the joint limits and seeded random restarts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from robots.description import RobotDescription
from robots.errors import JointVectorError, RobotConfigError, RobotError
from robots.urdf import urdf_file

# Float noise tolerated on a joint limit before a vector counts as outside it [rad].
LIMIT_TOLERANCE_RAD = 1e-9


class TargetError(RobotError, ValueError):
    """An IK target that is not a finite 3-vector in metres."""


@dataclass(frozen=True)
class IKResult:
    """Outcome of `Kinematics.ik`.

    q: joint angles [rad], always within the limits (the best found when success is False).
    success: residual_m <= tol_m. iterations: DLS iterations over all restarts.
    residual_m: distance from the end effector at q to the target [m].
    """

    q: np.ndarray
    success: bool
    iterations: int
    residual_m: float


@dataclass(frozen=True)
class IKSettings:
    """Damped-least-squares settings: damping [m], largest joint step per iteration [rad]."""

    damping_m: float = 1e-3
    max_step_rad: float = 0.3


def _deg(x: float) -> str:
    return f"{np.rad2deg(x):.3f}"


def check_joint_vector(desc: RobotDescription, q_rad: Sequence[float] | np.ndarray) -> np.ndarray:
    """`q_rad` as a float64 array after checking it; raises JointVectorError naming the fault.

    Faults: wrong length, non-finite values, a joint outside its limits (named, limits in degrees).
    """
    try:
        q = np.asarray(q_rad, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise JointVectorError(f"robot '{desc.name}': joint vector is not numeric: {exc}") from None
    if q.shape != (desc.n_joints,):
        raise JointVectorError(
            f"robot '{desc.name}' needs {desc.n_joints} joint values "
            f"({', '.join(desc.joint_names)}), got {q.size} (shape {q.shape})"
        )
    bad = [name for name, v in zip(desc.joint_names, q, strict=True) if not np.isfinite(v)]
    if bad:
        raise JointVectorError(f"robot '{desc.name}': joint values must be finite, got {q.tolist()} "
                               f"(bad: {', '.join(bad)})")
    for name, v, lo, hi in zip(desc.joint_names, q, desc.lower, desc.upper, strict=True):
        if v < lo - LIMIT_TOLERANCE_RAD or v > hi + LIMIT_TOLERANCE_RAD:
            raise JointVectorError(
                f"robot '{desc.name}': joint '{name}' = {_deg(v)} deg is outside its limits "
                f"[{_deg(lo)}, {_deg(hi)}] deg"
            )
    return q


def check_target(target_m: Sequence[float] | np.ndarray) -> np.ndarray:
    """`target_m` as a (3,) float64 array; raises TargetError unless it is a finite 3-vector."""
    try:
        t = np.asarray(target_m, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TargetError(f"IK target is not numeric: {exc}") from None
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise TargetError(f"IK target must be 3 finite numbers x y z [m], got {np.ravel(t).tolist()}")
    return t


class Kinematics:
    """Pinocchio kinematics of one robot description (model and data built once).

    Raises RobotConfigError if the URDF lacks a joint of the description or the ee frame.
    """

    def __init__(self, desc: RobotDescription, settings: IKSettings | None = None) -> None:
        self.desc = desc
        self.settings = settings or IKSettings()
        path = urdf_file(desc)
        try:
            self.model = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as exc:
            raise RobotConfigError(f"robot '{desc.name}': Pinocchio cannot load {path}: {exc}") from None
        self.data = self.model.createData()
        if not self.model.existFrame(desc.ee_frame):
            raise RobotConfigError(f"robot '{desc.name}': URDF {path} has no link '{desc.ee_frame}'")
        self.ee_id = self.model.getFrameId(desc.ee_frame)
        self._idx_q, self._idx_v = self._joint_indices(path)
        self._q_full = pin.neutral(self.model)

    def _joint_indices(self, path) -> tuple[np.ndarray, np.ndarray]:
        idx_q, idx_v = [], []
        for name in self.desc.joint_names:
            if not self.model.existJointName(name):
                raise RobotConfigError(f"robot '{self.desc.name}': URDF {path} has no joint '{name}'")
            joint = self.model.joints[self.model.getJointId(name)]
            if joint.nq != 1:
                raise RobotConfigError(
                    f"robot '{self.desc.name}': joint '{name}' has {joint.nq} position coordinates; "
                    "only 1-DOF revolute/prismatic joints with limits are supported"
                )
            idx_q.append(joint.idx_q)
            idx_v.append(joint.idx_v)
        return np.array(idx_q), np.array(idx_v)

    def _full(self, q: np.ndarray) -> np.ndarray:
        full = self._q_full.copy()
        full[self._idx_q] = q
        return full

    def fk_pose(self, q_rad: Sequence[float] | np.ndarray) -> np.ndarray:
        """End-effector pose (4x4, metres) at `q_rad`; raises JointVectorError for a bad vector."""
        q = check_joint_vector(self.desc, q_rad)
        return self._pose(q).homogeneous.copy()

    def fk_position(self, q_rad: Sequence[float] | np.ndarray) -> np.ndarray:
        """End-effector position (3,) [m] at `q_rad`; raises JointVectorError for a bad vector."""
        q = check_joint_vector(self.desc, q_rad)
        return self._pose(q).translation.copy()

    def _pose(self, q: np.ndarray) -> pin.SE3:
        pin.forwardKinematics(self.model, self.data, self._full(q))
        return pin.updateFramePlacement(self.model, self.data, self.ee_id)

    def jacobian(self, q_rad: Sequence[float] | np.ndarray) -> np.ndarray:
        """6 x n frame Jacobian of the ee frame, LOCAL_WORLD_ALIGNED (linear rows first)."""
        q = check_joint_vector(self.desc, q_rad)
        return self._jacobian(q)[:, self._idx_v]

    def _jacobian(self, q: np.ndarray) -> np.ndarray:
        """Full-model frame Jacobian at q; also leaves data.oMf[ee] updated."""
        return pin.computeFrameJacobian(
            self.model, self.data, self._full(q), self.ee_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )

    def _moved(self, joints: Sequence[int] | None) -> np.ndarray:
        if joints is None:
            return np.arange(self.desc.n_joints)
        moved = np.asarray(joints, dtype=int)
        if moved.size == 0 or np.any(moved < 0) or np.any(moved >= self.desc.n_joints):
            raise JointVectorError(
                f"robot '{self.desc.name}': IK joints {list(joints)} must be indices "
                f"0..{self.desc.n_joints - 1}"
            )
        return np.unique(moved)

    def ik(
        self,
        target_m: Sequence[float] | np.ndarray,
        q0: Sequence[float] | np.ndarray | None = None,
        joints: Sequence[int] | None = None,
        tol_m: float = 1e-4,
        max_iter: int = 100,
        restarts: int = 10,
        seed: int = 0,
    ) -> IKResult:
        """Joint angles putting the end effector at `target_m` [m], within the joint limits.

        Starts from `q0` (default: home), then up to `restarts` random starts (numpy RNG seeded by
        `seed`) for the moved `joints` (indices; default all, others stay at q0). An unreachable
        target gives success=False with the closest configuration found.
        Raises TargetError / JointVectorError for a bad target, q0 or joints.
        """
        target = check_target(target_m)
        start = self.desc.home if q0 is None else check_joint_vector(self.desc, q0)
        moved = self._moved(joints)
        lo, hi = self.desc.lower[moved], self.desc.upper[moved]
        rng = np.random.default_rng(seed)
        best_q, best_res, total = start.copy(), np.inf, 0
        for attempt in range(restarts + 1):
            q = start.copy()
            if attempt:
                q[moved] = rng.uniform(lo, hi)
            q, residual, used = self._dls(target, q, moved, tol_m, max_iter)
            total += used
            if residual < best_res:
                best_q, best_res = q, residual
            if best_res <= tol_m:
                break
        return IKResult(q=best_q, success=bool(best_res <= tol_m), iterations=total,
                        residual_m=float(best_res))

    def _dls(self, target: np.ndarray, q: np.ndarray, moved: np.ndarray, tol_m: float,
             max_iter: int) -> tuple[np.ndarray, float, int]:
        """One damped-least-squares descent from q; returns (q, residual [m], iterations)."""
        lo, hi = self.desc.lower[moved], self.desc.upper[moved]
        lam2 = self.settings.damping_m**2 * np.eye(3)
        cols = self._idx_v[moved]
        for it in range(max_iter):
            jac = self._jacobian(q)[:3, cols]
            err = target - self.data.oMf[self.ee_id].translation
            if np.linalg.norm(err) <= tol_m:
                return q, float(np.linalg.norm(err)), it
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2, err)
            peak = np.max(np.abs(dq))
            if peak > self.settings.max_step_rad:
                dq *= self.settings.max_step_rad / peak
            q = q.copy()
            q[moved] = np.clip(q[moved] + dq, lo, hi)
        return q, float(np.linalg.norm(target - self._pose(q).translation)), max_iter
