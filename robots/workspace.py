"""Workspace figures: reach of the wrist centre (any arm: `reach_m`), random reachable targets.

The reach is found numerically within the joint limits (a grid over the joints that move the
frame, then bounded L-BFGS-B from the best grid points), not from a closed-form formula, so a
scaled or limited arm gets its true figure. A URDF arm has no DH frames: its reach is the tool's,
from a fixed-seed sample of its joint space (`tool_reach_m`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from robots.description import RobotDescription
from robots.dh import dh_fk_batch, dh_rows
from robots.errors import RobotConfigError

# DH frame whose origin is the wrist centre of the catalogue arms (spherical wrist).
WRIST_CENTRE_FRAME = 4
GRID_POINTS_PER_JOINT = 25
REFINE_STARTS = 5
REACH_SAMPLES = 2048  # joint configurations a URDF arm's reach and policy motion are measured over
REACH_SEED = 0  # fixed: the same arm always gets the same figures (and so the same camera framing)


def _frame_origins(desc: RobotDescription, q_rad: np.ndarray, frame: int) -> np.ndarray:
    return dh_fk_batch(desc, q_rad)[:, frame, :3, 3]


@functools.lru_cache(maxsize=32)  # a deterministic search of ~0.25 s that every env, plant and trainer asks
def max_horizontal_reach_m(desc: RobotDescription, frame: int = WRIST_CENTRE_FRAME) -> float:
    """Largest distance [m] of DH frame `frame`'s origin from the J1 axis (z0), within the limits.

    Raises RobotConfigError for URDF robots or a frame index outside 1..n.
    """
    from scipy.optimize import minimize  # lazy: keeps `import robots` light

    rows = dh_rows(desc)
    if not 1 <= frame <= len(rows):
        raise RobotConfigError(f"frame index {frame} must be in 1..{len(rows)} for '{desc.name}'")
    # J1 turns about z0 and so cannot change the distance from it; joints past `frame` cannot move it.
    searched = np.arange(1, frame)
    home = desc.home

    def radius(q_sub: np.ndarray) -> np.ndarray:
        q = np.tile(home, (q_sub.shape[0], 1))
        q[:, searched] = q_sub
        xy = _frame_origins(desc, q, frame)[:, :2]
        return np.hypot(xy[:, 0], xy[:, 1])

    if searched.size == 0:
        return float(radius(np.zeros((1, 0)))[0])
    lo, hi = desc.lower[searched], desc.upper[searched]
    axes = [np.linspace(a, b, GRID_POINTS_PER_JOINT) for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, searched.size)
    values = radius(grid)
    best = float(values.max())
    bounds = list(zip(lo, hi, strict=True))
    for x0 in grid[np.argsort(values)[-REFINE_STARTS:]]:
        res = minimize(lambda x: -radius(x[None, :])[0], x0, method="L-BFGS-B", bounds=bounds)
        best = max(best, float(-res.fun))
    return best


def wrist_centre_reach_m(desc: RobotDescription) -> float:
    """Max horizontal distance [m] of the wrist centre (origin of DH frame 4) from the J1 axis."""
    return max_horizontal_reach_m(desc, WRIST_CENTRE_FRAME)


def reach_m(desc: RobotDescription) -> float:
    """The arm's reach [m], the scale its camera is framed by: the wrist-centre reach of a DH arm with a
    wrist (`wrist_centre_reach_m`, the catalogue arms), else the tool's (`tool_reach_m`)."""
    if desc.dh is not None and desc.n_joints >= WRIST_CENTRE_FRAME:
        return wrist_centre_reach_m(desc)
    return tool_reach_m(desc)


@functools.lru_cache(maxsize=32)
def tool_reach_m(desc: RobotDescription) -> float:
    """Largest distance [m] of the end effector from the base z axis over REACH_SAMPLES configurations of
    all joints within their limits (fixed seed), home included."""
    rng = np.random.default_rng(REACH_SEED)
    q = np.vstack([desc.home, sample_joint_configurations(desc, REACH_SAMPLES, rng, range(desc.n_joints))])
    xy = ee_positions(desc, q)[:, :2]
    return float(np.hypot(xy[:, 0], xy[:, 1]).max())


@functools.lru_cache(maxsize=32)
def policy_motion_m(desc: RobotDescription) -> float:
    """Farthest the policy joints move the end effector from its home position [m], over REACH_SAMPLES
    configurations of them within their limits (the other joints at home; fixed seed)."""
    rng = np.random.default_rng(REACH_SEED)
    positions = ee_positions(desc, np.vstack([desc.home, sample_joint_configurations(desc, REACH_SAMPLES, rng)]))
    return float(np.linalg.norm(positions[1:] - positions[0], axis=1).max())


def sample_joint_configurations(
    desc: RobotDescription,
    n: int,
    rng: np.random.Generator,
    joints: Sequence[int] | None = None,
    margin_rad: float = 0.0,
) -> np.ndarray:
    """(n, n_joints) configurations [rad]: `joints` (default desc.policy_joints) uniform within
    the limits shrunk by `margin_rad`, the other joints at home.

    Raises RobotConfigError if the margin leaves no range for some joint.
    """
    moved = np.asarray(desc.policy_joints if joints is None else joints, dtype=int)
    lo, hi = desc.lower[moved] + margin_rad, desc.upper[moved] - margin_rad
    if np.any(lo >= hi):
        raise RobotConfigError(f"margin {margin_rad} rad leaves no range for joints {moved.tolist()}")
    q = np.tile(desc.home, (n, 1))
    q[:, moved] = rng.uniform(lo, hi, size=(n, moved.size))
    return q


def flange_poses(desc: RobotDescription, q_rad: np.ndarray) -> np.ndarray:
    """(N, 4, 4) base-frame tool poses [m] of (N, n) configurations (DH table, else Pinocchio)."""
    q_rad = np.atleast_2d(q_rad)
    if desc.dh is not None:
        return dh_fk_batch(desc, q_rad)[:, -1]
    from robots.kinematics import Kinematics  # URDF robots only: Pinocchio model

    kin = Kinematics(desc)
    return np.array([kin.fk_pose(q) for q in q_rad])


def ee_positions(desc: RobotDescription, q_rad: np.ndarray) -> np.ndarray:
    """(N, 3) end-effector positions [m] of (N, n) configurations (DH table, else Pinocchio)."""
    return flange_poses(desc, q_rad)[:, :3, 3]


def sample_reachable_targets(
    desc: RobotDescription,
    n: int,
    rng: np.random.Generator,
    joints: Sequence[int] | None = None,
    margin_rad: float = 0.0,
    min_height_m: float | None = None,
    max_batches: int = 50,
) -> np.ndarray:
    """(n, 3) end-effector positions [m] of random configurations (see sample_joint_configurations).

    With `min_height_m`, targets below that height are rejected and redrawn.
    Raises RobotConfigError if too few targets pass after `max_batches` batches.
    """
    kept: list[np.ndarray] = []
    count = 0
    for _ in range(max_batches):
        pos = ee_positions(desc, sample_joint_configurations(desc, n, rng, joints, margin_rad))
        if min_height_m is not None:
            pos = pos[pos[:, 2] >= min_height_m]
        kept.append(pos)
        count += len(pos)
        if count >= n:
            return np.concatenate(kept)[:n]
    raise RobotConfigError(
        f"only {count} of {n} sampled targets of '{desc.name}' lie above {min_height_m} m; "
        "lower min_height_m or move other joints"
    )
