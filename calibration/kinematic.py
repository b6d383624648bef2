"""Kinematic calibration: link-length scale factors from (joint angles, observed end-effector position).

For standard DH, the flange position is *linear* in the link lengths: the rotations depend on the
joint angles and twists only, and row i adds R_0^{i-1}·Rz(q_i + offset)·(a_i, 0, d_i), which is the
vector from frame i-1's origin to frame i's in the nominal FK. Scaling row i by s_i scales that vector,
so p(q) = Σ_i s_i c_i(q) (+ a known tool offset) and the factors follow from one linear least-squares
solve (np.linalg.lstsq) — no iteration, no starting guess. One factor per DH row with a non-zero
length ("per_row"), or one for the whole arm ("global"). The result feeds `robots.description.scaled`:
the "calibrated IK/FK" of the sensitivity study.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from calibration.errors import CalibrationError, InsufficientDataError
from robots.description import RobotDescription, scaled
from robots.dh import dh_fk_batch, dh_rows

# A row whose d and a are both below this is a pure rotation: it has no length to scale [m].
MIN_LINK_LENGTH_M = 1e-9


@dataclass(frozen=True)
class KinematicCalibration:
    """Identified link scale factors for one robot (relative to its description's DH table).

    factors: one per DH row (1.0 for rows without length, or all equal in "global" mode).
    std: 1-sigma uncertainty of each factor (0 for rows not estimated). rms_residual_m: fit residual.
    """

    robot: str
    mode: str
    factors: tuple[float, ...]
    std: tuple[float, ...]
    rms_residual_m: float
    n_poses: int


def _length_rows(desc: RobotDescription) -> list[int]:
    return [i for i, r in enumerate(dh_rows(desc)) if abs(r.d_m) + abs(r.a_m) > MIN_LINK_LENGTH_M]


def _per_row_columns(desc: RobotDescription, contributions: np.ndarray) -> tuple[np.ndarray, list[int]]:
    rows = _length_rows(desc)
    return contributions[:, :, rows], rows


def _global_column(desc: RobotDescription, contributions: np.ndarray) -> tuple[np.ndarray, list[int]]:
    return contributions.sum(axis=2, keepdims=True), _length_rows(desc)


# mode name -> (design columns (N, 3, k), rows each column scales together)
MODES: dict[str, Callable[[RobotDescription, np.ndarray], tuple[np.ndarray, list[int]]]] = {
    "per_row": _per_row_columns,
    "global": _global_column,
}


@dataclass(frozen=True)
class KinematicConfig:
    """mode: a key of MODES. min_poses: observations needed (at least 2 per parameter is wise).
    max_condition: refuse a design matrix worse conditioned than this (poses too alike to separate
    the links)."""

    mode: str = "per_row"
    min_poses: int = 8
    max_condition: float = 1e4

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise CalibrationError(f"unknown kinematic mode '{self.mode}'; valid: {', '.join(sorted(MODES))}")


def link_contributions(desc: RobotDescription, q_rad: np.ndarray) -> np.ndarray:
    """(N, 3, n_rows): the base-frame vector each DH row adds to the flange position at each pose."""
    origins = dh_fk_batch(desc, q_rad)[:, :, :3, 3]
    return np.transpose(np.diff(origins, axis=1), (0, 2, 1))


def identify_link_scales(
    desc: RobotDescription,
    q_rad: np.ndarray,
    observed_m: np.ndarray,
    config: KinematicConfig | None = None,
    tool_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
) -> KinematicCalibration:
    """Least-squares link scale factors from poses (N, n_joints) [rad] and observed points (N, 3) [m,
    base frame]; the point is `tool_offset_m` in the flange frame (a marker), not scaled.

    Raises CalibrationError for URDF robots or wrong shapes, InsufficientDataError for too few, non-finite
    or degenerate observations (poses too alike: the message names the condition number).
    """
    config = config or KinematicConfig()
    q = np.asarray(q_rad, dtype=np.float64)
    obs = np.asarray(observed_m, dtype=np.float64)
    if desc.dh is None:
        raise CalibrationError(f"robot '{desc.name}' has no DH table: kinematic calibration needs a DH robot")
    if q.ndim != 2 or q.shape[1] != desc.n_joints or obs.shape != (q.shape[0], 3):
        raise CalibrationError(
            f"need poses (N, {desc.n_joints}) and observed positions (N, 3), got {q.shape} and {obs.shape}"
        )
    finite = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(obs), axis=1)
    if finite.sum() < config.min_poses:
        raise InsufficientDataError(
            f"only {int(finite.sum())} of {len(q)} poses usable ({int((~finite).sum())} with NaN/inf), "
            f"{config.min_poses} needed"
        )
    q, obs = q[finite], obs[finite]
    flange = dh_fk_batch(desc, q)[:, -1]
    tool = flange[:, :3, :3] @ np.asarray(tool_offset_m, dtype=np.float64)
    columns, rows = MODES[config.mode](desc, link_contributions(desc, q))
    a = columns.reshape(-1, columns.shape[2])
    b = (obs - tool).reshape(-1)
    cond = float(np.linalg.cond(a))
    if not np.isfinite(cond) or cond > config.max_condition:
        raise InsufficientDataError(
            f"the {len(q)} poses cannot separate the link lengths (condition number {cond:.3g} > "
            f"{config.max_condition:g}): use poses that differ in every joint, or mode 'global'"
        )
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    resid = b - a @ x
    dof = max(a.shape[0] - a.shape[1], 1)
    sigma2 = float(resid @ resid) / dof
    std_x = np.sqrt(np.diag(sigma2 * np.linalg.inv(a.T @ a)))
    factors, std = np.ones(desc.n_joints), np.zeros(desc.n_joints)
    if config.mode == "global":
        factors[rows], std[rows] = x[0], std_x[0]
    else:
        factors[rows], std[rows] = x, std_x
    return KinematicCalibration(
        robot=desc.name, mode=config.mode, factors=tuple(float(f) for f in factors),
        std=tuple(float(s) for s in std), rms_residual_m=float(np.sqrt(np.mean(resid.reshape(-1, 3) ** 2) * 3)),
        n_poses=len(q),
    )


def calibrated_description(desc: RobotDescription, calibration: KinematicCalibration) -> RobotDescription:
    """`desc` with its link lengths scaled by the identified factors (robots.description.scaled).

    Raises CalibrationError when the calibration was made for another robot or joint count.
    """
    if calibration.robot != desc.name or len(calibration.factors) != desc.n_joints:
        raise CalibrationError(
            f"kinematic calibration is for robot '{calibration.robot}' ({len(calibration.factors)} rows), "
            f"not '{desc.name}' ({desc.n_joints} rows): calibrate this robot"
        )
    return scaled(desc, calibration.factors)
