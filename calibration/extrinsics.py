"""Camera-to-robot-base extrinsics from a marker carried by the end effector.

The arm visits many poses; at each the marker's position in the base frame is known from forward
kinematics and its image position is detected. The camera pose is then the PnP solution over all
these 3-D/2-D pairs (cv2.solvePnPRansac to drop occluded or misdetected poses, refined with
cv2.solvePnPRefineLM). Convention: OpenCV camera frame (x right, y down, z forward);
`rotation`/`translation_m` map base-frame points into the camera frame: p_cam = R p_base + t.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.errors import CalibrationError, InsufficientDataError
from calibration.intrinsics import CameraIntrinsics, Rejection


@dataclass(frozen=True)
class CameraExtrinsics:
    """Pose of one camera relative to one robot's base: p_cam = R p_base + t (R row-major, t [m])."""

    camera: str
    robot: str
    rotation: tuple[float, ...]
    translation_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        r = self.R
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise CalibrationError("extrinsics rotation must be a proper 3x3 rotation matrix (9 values)")

    @classmethod
    def from_matrix(cls, camera: str, robot: str, rotation: np.ndarray, translation_m: np.ndarray
                    ) -> CameraExtrinsics:
        """From a 3x3 rotation and a 3-vector (base -> camera)."""
        return cls(camera, robot, tuple(float(x) for x in np.asarray(rotation).ravel()),
                   tuple(float(x) for x in np.asarray(translation_m).ravel()))

    @property
    def R(self) -> np.ndarray:  # noqa: N802 - the usual symbol
        """Rotation base -> camera (3x3)."""
        return np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)

    @property
    def t(self) -> np.ndarray:
        """Translation base -> camera [m] (3,)."""
        return np.asarray(self.translation_m, dtype=np.float64)

    @property
    def camera_position_m(self) -> np.ndarray:
        """The camera centre in the base frame [m]."""
        return -self.R.T @ self.t

    def to_camera(self, points_base_m: np.ndarray) -> np.ndarray:
        """Base-frame points (N, 3) [m] in the camera frame."""
        return np.atleast_2d(points_base_m) @ self.R.T + self.t

    def project(self, points_base_m: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
        """Pixels (N, 2) of base-frame points (N, 3) [m]."""
        rvec, _ = cv2.Rodrigues(self.R)
        pts = np.asarray(points_base_m, dtype=np.float64).reshape(-1, 1, 3)
        px, _ = cv2.projectPoints(pts, rvec, self.t, intrinsics.matrix, intrinsics.dist)
        return px.reshape(-1, 2)


def look_at_extrinsics(camera: str, robot: str, eye_m: Sequence[float], look_at_m: Sequence[float],
                       up: Sequence[float] = (0.0, 0.0, 1.0)) -> CameraExtrinsics:
    """The extrinsics of a camera at `eye_m` looking at `look_at_m` (base frame [m]), image up ~ `up`."""
    eye, target = np.asarray(eye_m, float), np.asarray(look_at_m, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise CalibrationError("camera 'up' is parallel to its viewing direction: pick another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    return CameraExtrinsics.from_matrix(camera, robot, r, -r @ eye)


def pose_error(estimate: CameraExtrinsics, truth: CameraExtrinsics) -> tuple[float, float]:
    """(camera-centre distance [m], rotation angle [rad]) between two extrinsics."""
    dpos = float(np.linalg.norm(estimate.camera_position_m - truth.camera_position_m))
    rel = estimate.R @ truth.R.T
    angle = float(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)))
    return dpos, angle


@dataclass(frozen=True)
class ExtrinsicsConfig:
    """min_poses: usable marker observations needed. ransac_threshold_px: reprojection error above
    which an observation is an outlier. min_spread_m: the marker positions must spread at least this
    (std) along their two main directions, else the pose is ill-determined (collinear points)."""

    min_poses: int = 8
    ransac_threshold_px: float = 3.0
    min_spread_m: float = 0.05


@dataclass(frozen=True)
class ExtrinsicsResult:
    """The camera pose, RMS reprojection error [px] of the inliers, and used / rejected observations."""

    extrinsics: CameraExtrinsics
    rms_px: float
    used: tuple[str, ...]
    rejected: tuple[Rejection, ...]


def _rejections(rejected: Sequence[Rejection]) -> str:
    return "; ".join(f"{r.name}: {r.reason}" for r in rejected) or "none"


def estimate_extrinsics(
    points_base_m: np.ndarray,
    pixels: np.ndarray,
    intrinsics: CameraIntrinsics,
    robot: str,
    config: ExtrinsicsConfig | None = None,
    names: Sequence[str] | None = None,
) -> ExtrinsicsResult:
    """Camera pose from marker positions (N, 3) [m, base frame] and their pixels (N, 2).

    A row of `pixels` that is NaN is a pose where the marker was not detected (reported as rejected).
    Raises InsufficientDataError when fewer than config.min_poses observations are usable, when the
    marker positions are (nearly) collinear, or when no consistent pose is found; CalibrationError
    for arrays of the wrong shape.
    """
    config = config or ExtrinsicsConfig()
    pts = np.asarray(points_base_m, dtype=np.float64)
    px = np.asarray(pixels, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or px.shape != (pts.shape[0], 2):
        raise CalibrationError(f"need (N, 3) points and (N, 2) pixels, got {pts.shape} and {px.shape}")
    names = list(names) if names is not None else [f"pose {i}" for i in range(len(pts))]
    seen = np.all(np.isfinite(px), axis=1) & np.all(np.isfinite(pts), axis=1)
    rejected = [Rejection(n, "marker not detected") for n, ok in zip(names, seen, strict=True) if not ok]
    idx = np.flatnonzero(seen)
    if idx.size < config.min_poses:
        raise InsufficientDataError(
            f"only {idx.size} of {len(pts)} poses usable, {config.min_poses} needed; "
            f"rejected: {_rejections(rejected)}"
        )
    spread = np.linalg.svd(pts[idx] - pts[idx].mean(axis=0), compute_uv=False) / np.sqrt(idx.size)
    if spread[1] < config.min_spread_m:
        raise InsufficientDataError(
            f"the {idx.size} marker positions are (nearly) collinear (spread {spread[1] * 1000:.1f} mm < "
            f"{config.min_spread_m * 1000:.0f} mm): move more joints between poses"
        )
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        pts[idx], px[idx], intrinsics.matrix, intrinsics.dist, reprojectionError=config.ransac_threshold_px,
        iterationsCount=200, flags=cv2.SOLVEPNP_SQPNP,
    )
    if not ok or inliers is None or len(inliers) < config.min_poses:
        n_in = 0 if inliers is None else len(inliers)
        raise InsufficientDataError(
            f"no camera pose agrees with {config.min_poses} or more of the {idx.size} observations "
            f"({n_in} inliers within {config.ransac_threshold_px} px): check the intrinsics and the marker"
        )
    keep = idx[np.sort(inliers.ravel())]
    rvec, tvec = cv2.solvePnPRefineLM(pts[keep], px[keep], intrinsics.matrix, intrinsics.dist, rvec, tvec)
    r, _ = cv2.Rodrigues(rvec)
    extr = CameraExtrinsics.from_matrix(intrinsics.camera, robot, r, tvec.ravel())
    err = np.linalg.norm(extr.project(pts[idx], intrinsics) - px[idx], axis=1)
    for i, e in zip(idx, err, strict=True):
        if i not in keep:
            rejected.append(Rejection(names[i], f"outlier: reprojection {e:.1f} px > {config.ransac_threshold_px} px"))
    inlier_err = np.linalg.norm(extr.project(pts[keep], intrinsics) - px[keep], axis=1)
    return ExtrinsicsResult(extr, float(np.sqrt(np.mean(inlier_err**2))), tuple(names[i] for i in keep),
                            tuple(rejected))
