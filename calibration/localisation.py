"""Target localisation: find a coloured ball in an image, put it in 3-D, and track it.

1. Detection: an HSV colour threshold (hue around the ball's colour, enough saturation and
   brightness), the largest contour, its centroid (cv2.moments) and equivalent radius.
2. 3-D position, by one of `BACKPROJECTIONS` (one calibrated camera):
   - "plane": the viewing ray through the centroid intersected with a known plane (a table);
   - "sphere": the depth along the ray from the ball's known radius and its apparent size
     (coarser: the image radius is a few pixels, and the disc-area radius ignores perspective);
   - "sphere-outline": the ball's outline is the image of the cone tangent to it, so the rays through
     its outline all make one angle with the ray to the centre; a least-squares fit of that cone to the
     outline's rays gives the centre's direction and, with the known radius, its distance, exact off the
     optical axis too (`sphere_cone`);
   and `triangulate` for two calibrated views (cv2.triangulatePoints, the most accurate).
3. Tracking: a filterpy KalmanFilter, constant-velocity model, measurement noise from the measured
   detection error, Mahalanobis gating of outliers, and a LOST state after N missed detections.
"""

from __future__ import annotations

import colorsys
import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.errors import CalibrationError, LocalisationError
from calibration.extrinsics import CameraExtrinsics
from calibration.intrinsics import CameraIntrinsics

RGB = tuple[float, float, float]


# ---------------------------------------------------------------------------------------- detection
@dataclass(frozen=True)
class BlobDetectorConfig:
    """Colour threshold around `rgb` (0..1): hue within +-hue_tol_deg, saturation and value (0..1)
    at least min_saturation / min_value. Blobs smaller than min_area_px are ignored, and so are blobs
    filling less than min_fill_ratio of their enclosing circle (a ball partly hidden behind the arm:
    its centroid would be off by pixels). max_outline_deviation: where given, blobs whose outline leaves
    their moment ellipse by more than this fraction of its minor semi-axis are ignored too (a bite taken
    out of the ball by an occluder; a polygonal render of a sphere deviates by about 0.04)."""

    rgb: RGB = (1.0, 0.95, 0.2)
    hue_tol_deg: float = 12.0
    min_saturation: float = 0.35
    min_value: float = 0.2
    min_area_px: float = 6.0
    min_fill_ratio: float = 0.8
    max_outline_deviation: float | None = None

    def __post_init__(self) -> None:
        if self.max_outline_deviation is not None and not self.max_outline_deviation > 0:
            raise CalibrationError("BlobDetectorConfig.max_outline_deviation must be positive (or None), got "
                                   f"{self.max_outline_deviation}")


@dataclass(frozen=True)
class Ellipse:
    """The ellipse with a filled region's area and second moments: centre (x, y) [px], semi-axes along
    `axes` (two unit column vectors, 2x2, major last) [px]."""

    centre_px: tuple[float, float]
    semi_axes_px: tuple[float, float]
    axes: tuple[tuple[float, float], tuple[float, float]]

    def outline(self, n_points: int = 64) -> np.ndarray:
        """`n_points` points (N, 2) [px] evenly around the ellipse."""
        phi = np.linspace(0.0, 2.0 * math.pi, n_points, endpoint=False)
        unit = np.stack([np.cos(phi), np.sin(phi)]) * np.asarray(self.semi_axes_px)[:, None]
        return (np.asarray(self.centre_px)[:, None] + np.asarray(self.axes) @ unit).T


@dataclass(frozen=True)
class Blob:
    """One detection: centroid (x, y) [px, OpenCV coordinates], area [px²], equivalent radius [px], and the
    moment ellipse of the filled region (None where it was not measured)."""

    centre_px: tuple[float, float]
    area_px: float
    ellipse: Ellipse | None = None

    @property
    def radius_px(self) -> float:
        """Radius of the disc with the blob's area [px]."""
        return math.sqrt(self.area_px / math.pi)


def colour_mask(image_rgb: np.ndarray, config: BlobDetectorConfig) -> np.ndarray:
    """uint8 mask (255 = pixel of the configured colour) of an RGB uint8 image."""
    img = np.asarray(image_rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] < 3:
        raise CalibrationError(f"detection needs an HxWx3 uint8 RGB image, got {img.dtype} {img.shape}")
    hsv = cv2.cvtColor(np.ascontiguousarray(img[:, :, :3]), cv2.COLOR_RGB2HSV)
    hue = colorsys.rgb_to_hsv(*config.rgb)[0] * 180.0  # OpenCV hue is 0..180
    tol = config.hue_tol_deg / 2.0
    dh = np.abs(hsv[:, :, 0].astype(np.float32) - hue)
    dh = np.minimum(dh, 180.0 - dh)
    ok = (dh <= tol) & (hsv[:, :, 1] >= config.min_saturation * 255) & (hsv[:, :, 2] >= config.min_value * 255)
    return ok.astype(np.uint8) * 255


def moment_ellipse(contour: np.ndarray) -> Ellipse | None:
    """The moment ellipse of the region a contour (N, 1, 2) [px] encloses, holes filled (a specular highlight
    inside a ball is still the ball); None for a degenerate region."""
    x, y, w, h = cv2.boundingRect(contour)
    filled = np.zeros((h, w), np.uint8)
    cv2.drawContours(filled, [contour - np.array([x, y])], -1, 1, thickness=cv2.FILLED)
    m = cv2.moments(filled, binaryImage=True)
    if m["m00"] < 3:
        return None
    cov = np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / m["m00"]
    variances, axes = np.linalg.eigh(cov)
    if variances[0] <= 0:
        return None
    # a uniform elliptic disc of semi-axes a, b has variances a²/4 and b²/4 along its axes
    semi = 2.0 * np.sqrt(variances)
    centre = (x + m["m10"] / m["m00"], y + m["m01"] / m["m00"])
    return Ellipse((float(centre[0]), float(centre[1])), (float(semi[0]), float(semi[1])),
                   ((float(axes[0, 0]), float(axes[0, 1])), (float(axes[1, 0]), float(axes[1, 1]))))


def outline_deviation(contour: np.ndarray, ellipse: Ellipse) -> float:
    """The largest distance of the contour's points from the ellipse along its radii, as a fraction of the
    minor semi-axis (0: the outline is the ellipse)."""
    rel = contour.reshape(-1, 2).astype(np.float64) - np.asarray(ellipse.centre_px)
    local = rel @ np.asarray(ellipse.axes)  # coordinates along the two axes
    scaled = np.linalg.norm(local / np.asarray(ellipse.semi_axes_px), axis=1)
    # the contour runs through the boundary pixels' centres, half a pixel inside the region's edge
    radius = np.linalg.norm(local, axis=1)
    edge = np.where(scaled > 0, radius / np.maximum(scaled, 1e-12), 0.0)
    return float(np.max(np.abs(radius + 0.5 - edge)) / ellipse.semi_axes_px[0])


def detect_blob(image_rgb: np.ndarray, config: BlobDetectorConfig | None = None) -> Blob | None:
    """The largest blob of the configured colour, or None when there is none big enough (or, with
    `max_outline_deviation`, whose outline is not an ellipse)."""
    config = config or BlobDetectorConfig()
    contours, _ = cv2.findContours(colour_mask(image_rgb, config), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    best, best_area, best_contour = None, 0.0, None
    for contour in contours:
        m = cv2.moments(contour)
        # the contour runs through the boundary pixels' centres: add half the perimeter (+1) to get
        # about the pixel count
        area = float(cv2.contourArea(contour)) + cv2.arcLength(contour, True) / 2.0 + 1.0
        if m["m00"] > 0 and area > best_area:
            best, best_area, best_contour = (m["m10"] / m["m00"], m["m01"] / m["m00"]), area, contour
    if best is None or best_area < config.min_area_px:
        return None
    _, enclosing_px = cv2.minEnclosingCircle(best_contour)
    if best_area < config.min_fill_ratio * math.pi * (enclosing_px + 0.5) ** 2:
        return None
    ellipse = moment_ellipse(best_contour)
    if config.max_outline_deviation is not None and (
            ellipse is None or outline_deviation(best_contour, ellipse) > config.max_outline_deviation):
        return None
    return Blob((float(best[0]), float(best[1])), best_area, ellipse)


# ---------------------------------------------------------------------------------------- geometry
def viewing_ray(pixel: Sequence[float], intrinsics: CameraIntrinsics, extrinsics: CameraExtrinsics
                ) -> tuple[np.ndarray, np.ndarray]:
    """(camera centre, unit direction) in the base frame of the ray through `pixel` (undistorted)."""
    pt = np.asarray(pixel, dtype=np.float64).reshape(1, 1, 2)
    norm = cv2.undistortPoints(pt, intrinsics.matrix, intrinsics.dist).reshape(2)
    d_cam = np.array([norm[0], norm[1], 1.0])
    d = extrinsics.R.T @ d_cam
    return extrinsics.camera_position_m, d / np.linalg.norm(d)


@dataclass(frozen=True)
class BackProjectionConfig:
    """Scene knowledge used to get depth from one view: a plane (point, normal) [m, base frame]
    for "plane", the ball's radius [m] for "sphere"."""

    plane_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    plane_normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    sphere_radius_m: float = 0.05


def on_plane(blob: Blob, intrinsics: CameraIntrinsics, extrinsics: CameraExtrinsics,
             config: BackProjectionConfig) -> np.ndarray:
    """Ray through the blob centre intersected with the plane; raises LocalisationError if it misses."""
    origin, d = viewing_ray(blob.centre_px, intrinsics, extrinsics)
    n, p0 = np.asarray(config.plane_normal, float), np.asarray(config.plane_point_m, float)
    denom = float(n @ d)
    if abs(denom) < 1e-9:
        raise LocalisationError("the viewing ray is parallel to the target plane: no intersection")
    s = float(n @ (p0 - origin)) / denom
    if s <= 0:
        raise LocalisationError("the target plane lies behind the camera: check the plane and extrinsics")
    return origin + s * d


def from_sphere_size(blob: Blob, intrinsics: CameraIntrinsics, extrinsics: CameraExtrinsics,
                     config: BackProjectionConfig) -> np.ndarray:
    """Centre at distance R / sin(angular radius) along the ray (angular radius from the blob radius)."""
    origin, d = viewing_ray(blob.centre_px, intrinsics, extrinsics)
    f = math.sqrt(intrinsics.fx_px * intrinsics.fy_px)
    angular = math.atan(blob.radius_px / f)
    return origin + (config.sphere_radius_m / math.sin(angular)) * d


def sphere_cone(blob: Blob, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, float]:
    """(unit direction of the ball's centre in the camera frame, sine of its angular radius) from the
    outline: every ray r through the outline makes the cone's half-angle a with the axis d, r.d = cos a,
    so v = d / cos a solves r.v = 1 in the least-squares sense over the outline's (undistorted) rays.
    Raises LocalisationError for a blob without an ellipse or an outline no cone fits."""
    if blob.ellipse is None:
        raise LocalisationError("the blob has no outline ellipse: detect it with detect_blob")
    pts = blob.ellipse.outline().reshape(-1, 1, 2)
    norm = cv2.undistortPoints(pts, intrinsics.matrix, intrinsics.dist).reshape(-1, 2)
    rays = np.hstack([norm, np.ones((len(norm), 1))])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    v, *_ = np.linalg.lstsq(rays, np.ones(len(rays)), rcond=None)
    length = float(np.linalg.norm(v))
    if not length > 1.0:
        raise LocalisationError(f"the blob's outline fits no cone (|v| = {length:.4f} <= 1): not a ball's image")
    return v / length, math.sqrt(1.0 - 1.0 / length**2)


def from_sphere_outline(blob: Blob, intrinsics: CameraIntrinsics, extrinsics: CameraExtrinsics,
                        config: BackProjectionConfig) -> np.ndarray:
    """Centre at distance R / sin(a) along the axis of the cone tangent to the ball (`sphere_cone`), in the
    base frame [m]. Raises LocalisationError (see `sphere_cone`)."""
    direction, sin_a = sphere_cone(blob, intrinsics)
    centre_cam = (config.sphere_radius_m / sin_a) * direction
    return extrinsics.R.T @ (centre_cam - extrinsics.t)


BackProjection = Callable[[Blob, CameraIntrinsics, CameraExtrinsics, BackProjectionConfig], np.ndarray]
BACKPROJECTIONS: dict[str, BackProjection] = {"plane": on_plane, "sphere": from_sphere_size,
                                              "sphere-outline": from_sphere_outline}


def triangulate(pixels: Sequence[Sequence[float]],
                cameras: Sequence[tuple[CameraIntrinsics, CameraExtrinsics]]) -> np.ndarray:
    """3-D point [m, base frame] seen at `pixels` (two) by two calibrated cameras (cv2.triangulatePoints
    on undistorted points). Raises LocalisationError for other than two views or parallel rays."""
    if len(pixels) != 2 or len(cameras) != 2:
        raise LocalisationError(f"triangulation needs exactly 2 views with one pixel each, got {len(pixels)}")
    norm, proj = [], []
    for px, (intr, extr) in zip(pixels, cameras, strict=True):
        pt = np.asarray(px, float).reshape(1, 1, 2)
        norm.append(cv2.undistortPoints(pt, intr.matrix, intr.dist).reshape(2, 1))
        proj.append(np.hstack([extr.R, extr.t[:, None]]))
    x = cv2.triangulatePoints(proj[0], proj[1], norm[0], norm[1]).ravel()
    if abs(x[3]) < 1e-12:
        raise LocalisationError("the views' rays are parallel: triangulation has no finite point")
    return x[:3] / x[3]


@dataclass(frozen=True)
class Localisation:
    """A located target: position [m, base frame] and the detection it came from."""

    position_m: np.ndarray
    blob: Blob


class TargetLocaliser:
    """Detect the target in an image of one calibrated camera and back-project it (method by name)."""

    def __init__(self, intrinsics: CameraIntrinsics, extrinsics: CameraExtrinsics, method: str = "plane",
                 detector: BlobDetectorConfig | None = None, scene: BackProjectionConfig | None = None) -> None:
        if method not in BACKPROJECTIONS:
            raise CalibrationError(f"unknown localisation method '{method}'; valid: {', '.join(BACKPROJECTIONS)}")
        if extrinsics.camera != intrinsics.camera:
            raise CalibrationError(
                f"extrinsics are for camera '{extrinsics.camera}', intrinsics for '{intrinsics.camera}': "
                "calibrate both on the same camera"
            )
        self.intrinsics, self.extrinsics = intrinsics, extrinsics
        self.method = method
        self.detector = detector or BlobDetectorConfig()
        self.scene = scene or BackProjectionConfig()

    def locate(self, image_rgb: np.ndarray) -> Localisation | None:
        """The target's position, or None when it is not detected. Raises CalibrationError when the
        image size differs from the calibrated one."""
        h, w = np.asarray(image_rgb).shape[:2]
        if (w, h) != self.intrinsics.image_size:
            raise CalibrationError(
                f"image is {w}x{h} but the camera was calibrated at "
                f"{self.intrinsics.width_px}x{self.intrinsics.height_px}: recalibrate or resize"
            )
        blob = detect_blob(image_rgb, self.detector)
        if blob is None:
            return None
        position = BACKPROJECTIONS[self.method](blob, self.intrinsics, self.extrinsics, self.scene)
        return Localisation(position, blob)


def detection_error_std_m(estimates_m: np.ndarray, truths_m: np.ndarray) -> float:
    """Per-axis RMS localisation error [m] over matched (N, 3) estimates and true positions: the
    measurement noise to give the tracker (TrackerConfig.measurement_std_m)."""
    est, truth = np.atleast_2d(estimates_m), np.atleast_2d(truths_m)
    if est.shape != truth.shape or est.shape[0] == 0:
        raise CalibrationError(f"need matching non-empty (N, 3) arrays, got {est.shape} and {truth.shape}")
    return float(np.sqrt(np.mean((est - truth) ** 2)))


# ---------------------------------------------------------------------------------------- tracking
class TrackStatus(enum.Enum):
    """WAITING: no detection yet; TRACKING: updated this tick; COASTING: predicted through a miss;
    LOST: too many misses in a row (no estimate until the target is detected again)."""

    WAITING = "waiting"
    TRACKING = "tracking"
    COASTING = "coasting"
    LOST = "lost"


@dataclass(frozen=True)
class TrackerConfig:
    """dt_s: tick period. measurement_std_m: detection noise per axis (measure it:
    `detection_error_std_m`). accel_std_m_s2: white-acceleration process noise. gate_chi2: squared
    Mahalanobis distance beyond which a measurement is an outlier (3 dof; 16.3 = 99.9 %).
    lost_after_misses: consecutive misses (no detection or outlier) that make the track LOST.
    initial_velocity_std_m_s: prior velocity uncertainty of a new track."""

    dt_s: float = 0.1
    measurement_std_m: float = 0.01
    accel_std_m_s2: float = 0.2
    gate_chi2: float = 16.27
    lost_after_misses: int = 5
    initial_velocity_std_m_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("dt_s", "measurement_std_m", "accel_std_m_s2", "gate_chi2", "initial_velocity_std_m_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise CalibrationError(f"TrackerConfig.{name} must be positive, got {value}")
        if self.lost_after_misses < 1:
            raise CalibrationError(f"TrackerConfig.lost_after_misses must be >= 1, got {self.lost_after_misses}")


@dataclass(frozen=True)
class TrackState:
    """The tracker after one update: status, position [m] (None while WAITING or LOST), velocity
    [m/s], consecutive misses, and whether this tick's measurement was gated out as an outlier."""

    status: TrackStatus
    position_m: np.ndarray | None
    velocity_m_s: np.ndarray | None
    misses: int
    outlier: bool


class TargetTracker:
    """Constant-velocity Kalman tracker of one target (state order x, vx, y, vy, z, vz)."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the track (status WAITING)."""
        # imported here: filterpy imports scipy.stats (about a second of CPU), which the importers of this module
        # that never track (the stand-in arm and its camera's process, through calibration.sim_capture) skip
        from filterpy.common import Q_discrete_white_noise
        from filterpy.kalman import KalmanFilter

        cfg = self.config
        kf = KalmanFilter(dim_x=6, dim_z=3)
        f1 = np.array([[1.0, cfg.dt_s], [0.0, 1.0]])
        kf.F = np.kron(np.eye(3), f1)
        kf.H = np.kron(np.eye(3), np.array([[1.0, 0.0]]))
        kf.R = np.eye(3) * cfg.measurement_std_m**2
        kf.Q = Q_discrete_white_noise(dim=2, dt=cfg.dt_s, var=cfg.accel_std_m_s2**2, block_size=3)
        self._kf = kf
        self.status = TrackStatus.WAITING
        self.misses = 0

    def _start(self, z: np.ndarray) -> None:
        cfg = self.config
        self._kf.x = np.kron(z, [1.0, 0.0]).reshape(6, 1)
        self._kf.P = np.kron(np.eye(3), np.diag([cfg.measurement_std_m**2, cfg.initial_velocity_std_m_s**2]))
        self.status, self.misses = TrackStatus.TRACKING, 0

    def _gated(self, z: np.ndarray) -> bool:
        kf = self._kf
        y = z.reshape(3, 1) - kf.H @ kf.x
        s = kf.H @ kf.P @ kf.H.T + kf.R
        return (y.T @ np.linalg.solve(s, y)).item() > self.config.gate_chi2

    def update(self, measurement_m: Sequence[float] | np.ndarray | None) -> TrackState:
        """One tick: predict, then fuse `measurement_m` (3,) [m] unless it is None (a miss) or an outlier.

        Raises CalibrationError for a measurement that is not 3 finite numbers.
        """
        z = None
        if measurement_m is not None:
            z = np.asarray(measurement_m, dtype=np.float64).ravel()
            if z.shape != (3,) or not np.all(np.isfinite(z)):
                raise CalibrationError(f"a measurement is 3 finite numbers [m], got {z.tolist()}")
        if self.status in (TrackStatus.WAITING, TrackStatus.LOST):
            if z is not None:
                self._start(z)
            return self.state(outlier=False)
        self._kf.predict()
        outlier = z is not None and self._gated(z)
        if z is None or outlier:
            self.misses += 1
            lost = self.misses >= self.config.lost_after_misses
            self.status = TrackStatus.LOST if lost else TrackStatus.COASTING
        else:
            self._kf.update(z.reshape(3, 1))
            self.status, self.misses = TrackStatus.TRACKING, 0
        return self.state(outlier=outlier)

    def state(self, outlier: bool = False) -> TrackState:
        """The current estimate (no update)."""
        if self.status in (TrackStatus.WAITING, TrackStatus.LOST):
            return TrackState(self.status, None, None, self.misses, outlier)
        x = self._kf.x.ravel()
        return TrackState(self.status, x[0::2].copy(), x[1::2].copy(), self.misses, outlier)

    @property
    def position_m(self) -> np.ndarray | None:
        """The estimated position [m], None while WAITING or LOST."""
        return self.state().position_m
