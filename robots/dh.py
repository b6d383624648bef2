"""Forward kinematics straight from a standard-DH table (numpy), independent of any URDF.

Standard (distal) DH, one row per joint:  T_i = Rz(q_i + theta_offset) · Tz(d) · Tx(a) · Rx(alpha).
Frame 0 is the base frame; frame i is fixed to link i; frame n is the flange. This module is the
reference the URDF (and so pybullet and Pinocchio) is tested against.
"""

from __future__ import annotations

import numpy as np

from robots.description import DHRow, RobotDescription
from robots.errors import JointVectorError, RobotConfigError


def dh_rows(desc: RobotDescription) -> tuple[DHRow, ...]:
    """The DH rows of `desc`. Raises RobotConfigError for URDF-only robots."""
    if desc.dh is None:
        raise RobotConfigError(
            f"robot '{desc.name}' has no DH table (it comes from a URDF); use robots.kinematics.Kinematics"
        )
    return desc.dh


def row_transforms(rows: tuple[DHRow, ...], q_rad: np.ndarray) -> np.ndarray:
    """(..., n, 4, 4) transforms Rz(q+offset)·Tz(d)·Tx(a)·Rx(alpha) of every row; q_rad is (..., n)."""
    d = np.array([r.d_m for r in rows])
    a = np.array([r.a_m for r in rows])
    alpha = np.array([r.alpha_rad for r in rows])
    theta = np.asarray(q_rad, dtype=np.float64) + np.array([r.theta_offset_rad for r in rows])
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.broadcast_to(np.cos(alpha), theta.shape), np.broadcast_to(np.sin(alpha), theta.shape)
    out = np.zeros(theta.shape + (4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2], out[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2], out[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    out[..., 2, 1], out[..., 2, 2], out[..., 2, 3] = sa, ca, np.broadcast_to(d, theta.shape)
    out[..., 3, 3] = 1.0
    return out


def dh_fk_batch(desc: RobotDescription, q_rad: np.ndarray) -> np.ndarray:
    """Every frame for a batch of configurations: (N, n+1, 4, 4), frame 0 the base (identity).

    `q_rad` is (N, n). Raises JointVectorError for a wrong shape, RobotConfigError without DH.
    """
    rows = dh_rows(desc)
    q = np.asarray(q_rad, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != len(rows):
        raise JointVectorError(
            f"robot '{desc.name}': expected joint vectors of length {len(rows)}, got shape {q.shape}"
        )
    steps = row_transforms(rows, q)
    frames = np.empty((q.shape[0], len(rows) + 1, 4, 4))
    frames[:, 0] = np.eye(4)
    for i in range(len(rows)):
        frames[:, i + 1] = frames[:, i] @ steps[:, i]
    return frames


def dh_fk(desc: RobotDescription, q_rad: np.ndarray) -> list[np.ndarray]:
    """All n+1 frames (base, link1 .. flange) as 4x4 arrays for one configuration [rad]."""
    q = np.asarray(q_rad, dtype=np.float64)
    if q.shape != (desc.n_joints,):
        raise JointVectorError(
            f"robot '{desc.name}': expected {desc.n_joints} joint angles, got shape {q.shape}"
        )
    return list(dh_fk_batch(desc, q[None, :])[0])


def dh_ee_pose(desc: RobotDescription, q_rad: np.ndarray) -> np.ndarray:
    """The flange pose (frame n) as a 4x4 array [m] for one configuration [rad]."""
    return dh_fk(desc, q_rad)[-1]


def dh_ee_position(desc: RobotDescription, q_rad: np.ndarray) -> np.ndarray:
    """The flange position (3,) [m] for one configuration [rad]."""
    return dh_ee_pose(desc, q_rad)[:3, 3].copy()
