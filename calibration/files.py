"""Versioned calibration result files (JSON), validated on load, written atomically.

Every file carries: format, kind (intrinsics | extrinsics | kinematics), version, the camera and/or
robot it belongs to, and the payload. Loading checks all of them, so a file from another robot or
camera (or another image size) is refused with a message naming both, never used silently.
A write goes to a temporary file in the same folder and is renamed over the target only when it is
complete: a failed calibration leaves the previous file untouched.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from calibration.errors import CalibrationFileError
from calibration.extrinsics import CameraExtrinsics
from calibration.intrinsics import CameraIntrinsics
from calibration.kinematic import KinematicCalibration
from robots.description import RobotDescription
from robots.files import atomic_write_text

FORMAT = "reach-stack-calibration"
VERSION = 1
KINDS: dict[str, type] = {
    "intrinsics": CameraIntrinsics,
    "extrinsics": CameraExtrinsics,
    "kinematics": KinematicCalibration,
}


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write_text(path, text)


def save_result(path: str | Path, result: Any, report: dict[str, Any] | None = None) -> Path:
    """Write one result (CameraIntrinsics, CameraExtrinsics or KinematicCalibration) with an optional
    report (residuals, used/rejected inputs). Returns the path."""
    kind = next((k for k, cls in KINDS.items() if isinstance(result, cls)), None)
    if kind is None:
        raise CalibrationFileError(f"cannot save a {type(result).__name__}; valid: {', '.join(KINDS)}")
    doc = {
        "format": FORMAT, "kind": kind, "version": VERSION,
        "created_unix_s": time.time(), "data": asdict(result), "report": report or {},
    }
    out = Path(path)
    _atomic_write_text(out, json.dumps(doc, indent=2) + "\n")
    return out


def _read(path: str | Path, kind: str) -> dict[str, Any]:
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise CalibrationFileError(f"calibration file '{p}' does not exist: run `reach-stack calibrate`") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise CalibrationFileError(f"calibration file '{p}' is not readable JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CalibrationFileError(f"'{p}' is not a reach-stack calibration file")
    if doc.get("kind") != kind:
        raise CalibrationFileError(f"'{p}' holds {doc.get('kind')!r} calibration, expected {kind!r}")
    if doc.get("version") != VERSION:
        raise CalibrationFileError(
            f"'{p}' has format version {doc.get('version')!r}; this reach-stack reads version {VERSION}: recalibrate"
        )
    return doc


def _build(path: str | Path, kind: str, data: Any) -> Any:
    cls = KINDS[kind]
    try:
        fields = dict(data)
        for key, value in fields.items():
            if isinstance(value, list):
                fields[key] = tuple(value)
        return cls(**fields)
    except (TypeError, ValueError) as exc:
        raise CalibrationFileError(f"'{path}': malformed {kind} data: {exc}") from None


def _check(path: str | Path, what: str, found: Any, expected: Any) -> None:
    if expected is not None and found != expected:
        raise CalibrationFileError(
            f"'{path}' was made for {what} {found!r}, not {expected!r}: calibrate this {what} "
            "or pass the matching file"
        )


def load_intrinsics(path: str | Path, camera: str | None = None,
                    image_size: tuple[int, int] | None = None) -> CameraIntrinsics:
    """Read intrinsics; refuse (CalibrationFileError) another camera or image size (width, height)."""
    doc = _read(path, "intrinsics")
    intr = _build(path, "intrinsics", doc["data"])
    _check(path, "camera", intr.camera, camera)
    _check(path, "image size", intr.image_size, None if image_size is None else tuple(image_size))
    return intr


def load_extrinsics(path: str | Path, camera: str | None = None, robot: str | None = None) -> CameraExtrinsics:
    """Read extrinsics; refuse (CalibrationFileError) another camera or robot."""
    doc = _read(path, "extrinsics")
    extr = _build(path, "extrinsics", doc["data"])
    _check(path, "camera", extr.camera, camera)
    _check(path, "robot", extr.robot, robot)
    return extr


def load_kinematics(path: str | Path, robot: RobotDescription | None = None) -> KinematicCalibration:
    """Read a kinematic calibration; refuse (CalibrationFileError) another robot or joint count."""
    doc = _read(path, "kinematics")
    calib = _build(path, "kinematics", doc["data"])
    if robot is not None:
        _check(path, "robot", calib.robot, robot.name)
        _check(path, "number of DH rows", len(calib.factors), robot.n_joints)
    return calib
