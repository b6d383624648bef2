"""What an arm *is*: the `RobotDescription` dataclass and its standard-DH rows.

Pure data, no I/O. Angles are radians, lengths metres, rates per second.
Standard (distal) Denavit-Hartenberg convention, one row per joint:

    T_i = Rz(q_i + theta_offset) · Tz(d) · Tx(a) · Rx(alpha)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from robots.errors import RobotConfigError


@dataclass(frozen=True)
class DHRow:
    """One standard-DH row: d [m], a [m], alpha [rad], theta offset [rad]."""

    d_m: float
    a_m: float
    alpha_rad: float
    theta_offset_rad: float = 0.0


@dataclass(frozen=True)
class CameraPose:
    """Where the scene camera of an arm's setup looks from and at [m], in the base frame.

    Part of the setup, not of the kinematics: a description without one is framed from its reach
    (hal.sim.scene.default_camera_pose). Raises RobotConfigError for non-finite or equal points.
    """

    eye_m: tuple[float, float, float]
    look_at_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        for key in ("eye_m", "look_at_m"):
            value = getattr(self, key)
            if len(value) != 3 or not np.all(np.isfinite(value)):
                raise RobotConfigError(f"camera {key} must be three finite numbers x, y, z [m], got {value}")
        if np.allclose(self.eye_m, self.look_at_m):
            raise RobotConfigError(f"camera eye_m and look_at_m are the same point {self.eye_m}; the camera "
                                   "must look from one point at another")


@dataclass(frozen=True)
class RobotDescription:
    """One arm: kinematics, limits and what the policy moves.

    `dh` is None for a user's URDF robot (then `urdf_path` names the file and the
    kinematics come from the URDF alone). `camera` is the scene camera of the setup, if it
    has one. Arrays are tuples so the object stays hashable and immutable; use the `*_array`
    helpers for numpy views.
    """

    name: str
    source: str
    joint_names: tuple[str, ...]
    lower_rad: tuple[float, ...]
    upper_rad: tuple[float, ...]
    max_velocity_rad_s: tuple[float, ...]
    max_acceleration_rad_s2: tuple[float, ...]
    max_jerk_rad_s3: tuple[float, ...]
    home_rad: tuple[float, ...]
    policy_joints: tuple[int, ...] = (0, 1, 2)
    ee_frame: str = "ee"
    link_radii_m: tuple[float, ...] = ()
    dh: tuple[DHRow, ...] | None = None
    urdf_path: str | None = None
    base_link: str = "base_link"
    link_scale: tuple[float, ...] = field(default=())
    camera: CameraPose | None = None  # None: framed from the reach (the catalogue arms' framing)

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        per_joint = {
            "lower_rad": self.lower_rad,
            "upper_rad": self.upper_rad,
            "max_velocity_rad_s": self.max_velocity_rad_s,
            "max_acceleration_rad_s2": self.max_acceleration_rad_s2,
            "max_jerk_rad_s3": self.max_jerk_rad_s3,
            "home_rad": self.home_rad,
        }
        for key, values in per_joint.items():
            if len(values) != n:
                raise RobotConfigError(
                    f"robot '{self.name}': {key} has {len(values)} values, expected {n} "
                    f"(one per joint {list(self.joint_names)})"
                )
            if not np.all(np.isfinite(values)):
                raise RobotConfigError(f"robot '{self.name}': {key} must be finite, got {values}")
        if self.dh is not None and len(self.dh) != n:
            raise RobotConfigError(f"robot '{self.name}': {len(self.dh)} DH rows for {n} joints")
        lo, hi = np.asarray(self.lower_rad), np.asarray(self.upper_rad)
        if np.any(lo >= hi):
            raise RobotConfigError(f"robot '{self.name}': every lower limit must be below its upper")
        home = np.asarray(self.home_rad)
        if np.any(home < lo) or np.any(home > hi):
            raise RobotConfigError(f"robot '{self.name}': home pose lies outside the joint limits")
        for key in ("max_velocity_rad_s", "max_acceleration_rad_s2", "max_jerk_rad_s3"):
            if np.any(np.asarray(getattr(self, key)) <= 0):
                raise RobotConfigError(f"robot '{self.name}': {key} must be positive")
        if not self.policy_joints or any(j < 0 or j >= n for j in self.policy_joints):
            raise RobotConfigError(
                f"robot '{self.name}': policy_joints {self.policy_joints} must index 0..{n - 1}"
            )

    @property
    def n_joints(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    @property
    def label(self) -> str:
        """Name plus the link scale when scaled, e.g. 'puma560 (links x1.1)'."""
        if not self.link_scale or np.allclose(self.link_scale, 1.0):
            return self.name
        s = np.asarray(self.link_scale)
        text = f"{s[0]:g}" if np.allclose(s, s[0]) else ",".join(f"{x:g}" for x in s)
        return f"{self.name} (links x{text})"

    @property
    def lower(self) -> np.ndarray:
        """Lower joint limits [rad] as a float64 array."""
        return np.asarray(self.lower_rad, dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        """Upper joint limits [rad] as a float64 array."""
        return np.asarray(self.upper_rad, dtype=np.float64)

    @property
    def home(self) -> np.ndarray:
        """Home pose [rad] as a float64 array."""
        return np.asarray(self.home_rad, dtype=np.float64)

    @property
    def max_velocity(self) -> np.ndarray:
        """Max joint speeds [rad/s]."""
        return np.asarray(self.max_velocity_rad_s, dtype=np.float64)

    @property
    def max_acceleration(self) -> np.ndarray:
        """Max joint accelerations [rad/s²]."""
        return np.asarray(self.max_acceleration_rad_s2, dtype=np.float64)

    @property
    def max_jerk(self) -> np.ndarray:
        """Max joint jerks [rad/s³]."""
        return np.asarray(self.max_jerk_rad_s3, dtype=np.float64)


def nominal(desc: RobotDescription) -> RobotDescription:
    """The unscaled arm a `scaled()` description was made from (itself when not scaled)."""
    if not desc.link_scale or np.allclose(desc.link_scale, 1.0):
        return desc
    return replace(scaled(desc, 1.0 / np.asarray(desc.link_scale)), link_scale=())


def scaled(desc: RobotDescription, factor: float | Sequence[float]) -> RobotDescription:
    """A copy of a DH robot with link lengths (d and a of each row) scaled.

    `factor` is one number for all links or one per joint row, e.g. 1.05 for +5 %.
    Raises RobotConfigError for URDF robots, wrong lengths or non-positive factors.
    """
    if desc.dh is None:
        raise RobotConfigError(
            f"robot '{desc.name}' comes from a URDF; scaling needs a DH robot "
            "(scale the URDF's link origins yourself)"
        )
    factors = np.asarray(factor, dtype=np.float64)
    if factors.ndim == 0:
        factors = np.full(desc.n_joints, float(factors))
    if factors.shape != (desc.n_joints,):
        raise RobotConfigError(
            f"scale needs 1 or {desc.n_joints} factors for '{desc.name}', got {factors.size}"
        )
    if not np.all(np.isfinite(factors)) or np.any(factors <= 0):
        raise RobotConfigError(f"scale factors must be finite and positive, got {factors.tolist()}")
    rows = tuple(
        DHRow(r.d_m * f, r.a_m * f, r.alpha_rad, r.theta_offset_rad)
        for r, f in zip(desc.dh, factors, strict=True)
    )
    base = np.asarray(desc.link_scale) if desc.link_scale else np.ones(desc.n_joints)
    total = tuple(float(x) for x in base * factors)
    return replace(desc, dh=rows, link_scale=total)
