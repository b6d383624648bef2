"""Camera intrinsics from chessboard images (OpenCV: findChessboardCorners, cornerSubPix, calibrateCamera).

Pixel coordinates follow OpenCV: x right, y down, origin at the centre of the top-left pixel.
Every image is screened; rejected ones are reported with the reason (board not found, wrong image
size, a near-duplicate of an accepted view), and a calibration whose focal length is poorly
determined (views too alike, e.g. all fronto-parallel) is refused rather than returned.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibration.errors import BoardNotFoundError, CalibrationError, InsufficientDataError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

# Which distortion coefficients calibrateCamera estimates, by name (the rest are held at zero).
DISTORTION_MODELS: dict[str, int] = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "radial": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "full": 0,
}


@dataclass(frozen=True)
class ChessboardSpec:
    """A chessboard by its inner-corner grid (cols x rows) and square side [m]."""

    inner_cols: int = 7
    inner_rows: int = 5
    square_m: float = 0.04

    def __post_init__(self) -> None:
        if self.inner_cols < 3 or self.inner_rows < 3:
            raise CalibrationError(
                f"chessboard needs at least 3x3 inner corners, got {self.inner_cols}x{self.inner_rows}"
            )
        if not (math.isfinite(self.square_m) and self.square_m > 0):
            raise CalibrationError(
                f"chessboard square size must be a positive length [m], got {self.square_m}"
            )

    @classmethod
    def parse(cls, text: str, square_m: float) -> ChessboardSpec:
        """From 'COLSxROWS' (inner corners), e.g. '7x5'; raises CalibrationError otherwise."""
        try:
            cols, rows = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise CalibrationError(
                f"board '{text}' must be COLSxROWS inner corners, e.g. 7x5"
            ) from None
        return cls(cols, rows, square_m)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(cols, rows) as OpenCV wants it."""
        return self.inner_cols, self.inner_rows

    def object_points(self) -> np.ndarray:
        """Corner positions on the board plane (z = 0), (cols*rows, 3) float32 [m], OpenCV order."""
        grid = np.mgrid[0 : self.inner_cols, 0 : self.inner_rows].T.reshape(-1, 2)
        pts = np.zeros((grid.shape[0], 3), np.float32)
        pts[:, :2] = grid * self.square_m
        return pts


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera with distortion: focal lengths and principal point [px] for one image size."""

    camera: str
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_fov(cls, camera: str, fov_deg: float, width_px: int, height_px: int) -> CameraIntrinsics:
        """The ideal camera of a vertical field of view (pybullet's convention): fx = fy = (h/2)/tan(fov/2),
        principal point at the image centre ((w-1)/2, (h-1)/2 in OpenCV pixel coordinates)."""
        f = (height_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        return cls(camera, width_px, height_px, f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """Distortion coefficients as OpenCV wants them."""
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) [px]."""
        return self.width_px, self.height_px


@dataclass(frozen=True)
class IntrinsicsConfig:
    """Screening and solver settings.

    min_images: usable views needed. min_view_change_px: a view whose corners moved less than this
    (mean) from an accepted one is a duplicate. min_tilted_views / min_foreshortening: at least that
    many views must show the board tilted, i.e. opposite board edges differing in image length by
    that fraction (fronto-parallel views cannot fix the focal length: Zhang's degenerate case).
    max_focal_std_ratio: refuse when std(f)/f exceeds it. distortion: a key of DISTORTION_MODELS.
    subpix_window_px: half-size of the cornerSubPix search window.
    """

    min_images: int = 8
    min_view_change_px: float = 3.0
    min_tilted_views: int = 2
    min_foreshortening: float = 0.03
    max_focal_std_ratio: float = 0.01
    distortion: str = "radial"
    subpix_window_px: int = 3

    def __post_init__(self) -> None:
        if self.distortion not in DISTORTION_MODELS:
            raise CalibrationError(
                f"unknown distortion model '{self.distortion}'; valid: {', '.join(sorted(DISTORTION_MODELS))}"
            )
        if self.min_images < 3:
            raise CalibrationError(f"min_images must be >= 3 (Zhang's method), got {self.min_images}")


@dataclass(frozen=True)
class Rejection:
    """An input left out of a calibration, and why."""

    name: str
    reason: str


@dataclass(frozen=True)
class IntrinsicsResult:
    """The calibrated camera, its RMS reprojection error [px], the views used and rejected,
    and the 1-sigma uncertainty of fx, fy [px]."""

    intrinsics: CameraIntrinsics
    rms_px: float
    used: tuple[str, ...]
    rejected: tuple[Rejection, ...]
    focal_std_px: tuple[float, float] = field(default=(0.0, 0.0))


def to_gray(image: np.ndarray) -> np.ndarray:
    """An 8-bit grayscale view of an (H, W) or (H, W, 3) image; raises CalibrationError otherwise."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise CalibrationError(
            f"images must be uint8 HxW or HxWx3, got dtype {img.dtype} shape {img.shape}"
        )
    return img if img.ndim == 2 else cv2.cvtColor(img[:, :, :3], cv2.COLOR_RGB2GRAY)


def detect_board(image: np.ndarray, spec: ChessboardSpec, subpix_window_px: int = 3) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 1, 2) float32 [px], or None when the board is not found."""
    gray = to_gray(image)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, spec.pattern_size, flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    win = (subpix_window_px, subpix_window_px)
    return cv2.cornerSubPix(gray, corners, win, (-1, -1), criteria)


def load_images(folder: str | Path) -> tuple[list[str], list[np.ndarray]]:
    """File names and RGB images of every image file in `folder` (sorted by name).

    Raises CalibrationError when the folder does not exist or holds no readable image.
    """
    root = Path(folder)
    if not root.is_dir():
        raise CalibrationError(f"image folder '{root}' does not exist: pass a folder of calibration images")
    names, images = [], []
    for path in sorted(root.iterdir()):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            continue
        names.append(path.name)
        images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    if not images:
        raise CalibrationError(
            f"no readable image in '{root}' (looked for {', '.join(IMAGE_SUFFIXES)})"
        )
    return names, images


def _screen(
    images: Sequence[np.ndarray], names: Sequence[str], spec: ChessboardSpec, config: IntrinsicsConfig
) -> tuple[list[np.ndarray], list[str], list[Rejection], tuple[int, int]]:
    """Corners of the usable views, their names, the rejections, and the image size (w, h)."""
    size = to_gray(images[0]).shape[::-1]
    accepted: list[np.ndarray] = []
    used: list[str] = []
    rejected: list[Rejection] = []
    for name, image in zip(names, images, strict=True):
        gray = to_gray(image)
        if gray.shape[::-1] != size:
            rejected.append(Rejection(name, f"image size {gray.shape[1]}x{gray.shape[0]} differs from "
                                            f"the first image's {size[0]}x{size[1]}"))
            continue
        corners = detect_board(gray, spec, config.subpix_window_px)
        if corners is None:
            rejected.append(Rejection(name, f"{spec.inner_cols}x{spec.inner_rows} board not found"))
            continue
        shifts = [float(np.mean(np.linalg.norm((corners - c).reshape(-1, 2), axis=1))) for c in accepted]
        if shifts and min(shifts) < config.min_view_change_px:
            twin = used[int(np.argmin(shifts))]
            rejected.append(Rejection(name, f"near-duplicate of {twin} (corners moved "
                                            f"{min(shifts):.1f} px < {config.min_view_change_px} px)"))
            continue
        accepted.append(corners)
        used.append(name)
    return accepted, used, rejected, (int(size[0]), int(size[1]))


def foreshortening(corners: np.ndarray, spec: ChessboardSpec) -> float:
    """How tilted a view is: the largest |log| ratio of opposite board edge lengths in the image."""
    grid = corners.reshape(spec.inner_rows, spec.inner_cols, 2)

    def length(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.linalg.norm(a - b))

    top, bottom = length(grid[0, 0], grid[0, -1]), length(grid[-1, 0], grid[-1, -1])
    left, right = length(grid[0, 0], grid[-1, 0]), length(grid[0, -1], grid[-1, -1])
    return max(abs(math.log(top / bottom)), abs(math.log(left / right)))


def _rejection_text(rejected: Sequence[Rejection]) -> str:
    return "; ".join(f"{r.name}: {r.reason}" for r in rejected) or "none"


def calibrate_intrinsics(
    images: Sequence[np.ndarray],
    spec: ChessboardSpec,
    camera: str,
    config: IntrinsicsConfig | None = None,
    names: Sequence[str] | None = None,
) -> IntrinsicsResult:
    """Calibrate one camera from chessboard views.

    Raises BoardNotFoundError when no image shows the board, InsufficientDataError when fewer than
    config.min_images views are usable or the focal length is poorly determined (both messages
    list every rejected image and why), CalibrationError for unreadable input.
    """
    config = config or IntrinsicsConfig()
    if not images:
        raise InsufficientDataError("no calibration images given")
    names = list(names) if names is not None else [f"image {i}" for i in range(len(images))]
    if len(names) != len(images):
        raise CalibrationError(f"{len(names)} names for {len(images)} images")
    corners, used, rejected, size = _screen(images, names, spec, config)
    if not corners:
        raise BoardNotFoundError(
            f"the {spec.inner_cols}x{spec.inner_rows} inner-corner board was found in none of the "
            f"{len(images)} images: check --board (inner corners, not squares), focus and lighting"
        )
    if len(corners) < config.min_images:
        raise InsufficientDataError(
            f"only {len(corners)} of {len(images)} images usable, {config.min_images} needed; "
            f"rejected: {_rejection_text(rejected)}"
        )
    tilted = sum(foreshortening(c, spec) >= config.min_foreshortening for c in corners)
    if tilted < config.min_tilted_views:
        raise InsufficientDataError(
            f"views too alike: only {tilted} of {len(corners)} usable views show the board tilted "
            f"(opposite edges differing by >= {config.min_foreshortening:.0%}), {config.min_tilted_views} "
            "needed to determine the focal length: add views with the board tilted in different directions"
        )
    obj = [spec.object_points()] * len(corners)
    flags = DISTORTION_MODELS[config.distortion]
    rms, k, dist, _, _, std_intr, _, _ = cv2.calibrateCameraExtended(
        obj, corners, size, None, None, flags=flags
    )
    std = np.asarray(std_intr).ravel()
    focal_std = (float(std[0]), float(std[1]))
    ratio = max(focal_std[0] / k[0, 0], focal_std[1] / k[1, 1])
    if not np.isfinite(ratio) or ratio > config.max_focal_std_ratio:
        raise InsufficientDataError(
            f"{len(corners)} usable views leave the focal length undetermined (std/f = {ratio:.3g} > "
            f"{config.max_focal_std_ratio}): add views with the board tilted in different directions; "
            f"rejected: {_rejection_text(rejected)}"
        )
    intr = CameraIntrinsics(
        camera=camera, width_px=size[0], height_px=size[1], fx_px=float(k[0, 0]), fy_px=float(k[1, 1]),
        cx_px=float(k[0, 2]), cy_px=float(k[1, 2]), distortion=tuple(float(x) for x in np.ravel(dist)[:5]),
    )
    return IntrinsicsResult(intr, float(rms), tuple(used), tuple(rejected), focal_std)
