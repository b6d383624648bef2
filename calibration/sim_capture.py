"""Calibration images rendered by the sim backend, with the ground truth they were rendered from.

- a textured chessboard plane at many random poses in front of the camera (intrinsics);
- a small coloured ball carried by the end effector (a fixed offset along the tool axis, so the
  wrist does not hide it) over many random arm poses (extrinsics, kinematic calibration).
The scene's camera is the one being calibrated; its true intrinsics and pose come from its
CameraConfig (`sim_camera_truth`).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import pinocchio as pin

from calibration.extrinsics import CameraExtrinsics, look_at_extrinsics
from calibration.intrinsics import CameraIntrinsics, ChessboardSpec
from calibration.localisation import RGB
from hal.sim.scene import CameraConfig, SceneConfig, SimScene, default_camera_pose
from robots.description import nominal
from robots.workspace import flange_poses, sample_joint_configurations


def calibration_scene_config(width_px: int, height_px: int) -> SceneConfig:
    """The sim scene for calibration captures: the camera at `width_px` x `height_px`, no props (calibration
    attaches its own marker at the end effector)."""
    return SceneConfig(camera=CameraConfig(width_px=width_px, height_px=height_px))


@dataclass(frozen=True)
class SimCaptureConfig:
    """How the calibration views are made.

    board: the chessboard; texture_px_per_square: its texture resolution. board_distance_m: range of
    the board's distance from the camera; board_tilt_deg: max tilt about the board's two in-plane axes;
    board_roll_deg: max turn about its normal. marker_*: the ball on the end effector (radius [m],
    colour, offset [m] in the flange frame). pose_margin_rad: keep sampled arm poses this far
    from the joint limits.
    """

    board: ChessboardSpec = field(default_factory=ChessboardSpec)
    texture_px_per_square: int = 32
    board_distance_m: tuple[float, float] = (0.45, 0.8)
    board_tilt_deg: float = 45.0
    board_roll_deg: float = 20.0
    marker_radius_m: float = 0.03
    marker_rgb: RGB = (0.1, 0.85, 0.2)
    marker_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.08)
    pose_margin_rad: float = 0.2


# Where TinyRenderer's principal point lies relative to the image centre ((w-1)/2, (h-1)/2) in
# OpenCV pixel coordinates [px]: measured by rendering small balls at known points (320x240,
# 640x480, 84x84 and 321x241 all give (+0.5, -0.5) within 0.1 px).
TINY_RENDERER_PRINCIPAL_OFFSET_PX = (0.5, -0.5)


# The outline radius of a sphere as TinyRenderer draws it (a coarse polyhedron, its vertices on the sphere),
# over the sphere's radius: measured by fitting the tangent cone (calibration.localisation.sphere_cone) to
# balls of 3, 5 and 8 cm radius at 0.6-1.0 m across the 640x480 image, 81 renders: 0.9634 +- 0.0022 (range
# 0.959-0.968). A localiser of rendered balls uses this radius; a real ball has a factor of 1.
TINY_RENDERER_SPHERE_SILHOUETTE = 0.963


def camera_name(scene: SimScene) -> str:
    """The identity written into calibration files for the sim camera: "sim:ROBOT" for the camera of the nominal
    arm, which a plant with scaled links keeps (hal.open_arm.plant_description: the same camera, the same
    calibration files). A scene whose scaled arm frames the camera from its own reach (a training scene,
    hal.sim.scene.default_camera_pose) has another camera pose, so the name carries the scale
    ("sim:puma560 links x1.1"; one factor per DH row where they differ)."""
    desc = scene.description
    if not desc.link_scale or np.allclose(desc.link_scale, 1.0) or _has_nominal_camera(scene):
        return f"sim:{desc.name}"
    factors = sorted(set(desc.link_scale))
    scale = f"{factors[0]:g}" if len(factors) == 1 else "(" + ",".join(f"{f:g}" for f in desc.link_scale) + ")"
    return f"sim:{desc.name} links x{scale}"


def _has_nominal_camera(scene: SimScene) -> bool:
    """Whether the scene's camera is where the unscaled arm's is (within 1 um)."""
    eye_m, look_at_m = default_camera_pose(nominal(scene.description))
    return bool(np.allclose(scene.camera.eye_m, eye_m, atol=1e-6) and
                np.allclose(scene.camera.look_at_m, look_at_m, atol=1e-6))


def sim_camera_truth(scene: SimScene) -> tuple[CameraIntrinsics, CameraExtrinsics]:
    """The intrinsics and base->camera pose the scene's camera really has (robot base = world)."""
    cam = scene.camera
    ideal = CameraIntrinsics.from_fov(camera_name(scene), cam.fov_deg, cam.width_px, cam.height_px)
    dx, dy = TINY_RENDERER_PRINCIPAL_OFFSET_PX
    intr = replace(ideal, cx_px=ideal.cx_px + dx, cy_px=ideal.cy_px + dy)
    extr = look_at_extrinsics(camera_name(scene), scene.description.name, cam.eye_m, cam.look_at_m, cam.up)
    return intr, extr


def _board_texture(spec: ChessboardSpec, px_per_square: int, folder: Path) -> tuple[Path, float, float]:
    """A PNG of the board with a one-square white margin; returns (path, half width, half height) [m]."""
    squares_x, squares_y = spec.inner_cols + 1, spec.inner_rows + 1
    s = px_per_square
    img = np.full(((squares_y + 2) * s, (squares_x + 2) * s), 255, np.uint8)
    for r in range(squares_y):
        for c in range(squares_x):
            if (r + c) % 2 == 0:
                img[(r + 1) * s : (r + 2) * s, (c + 1) * s : (c + 2) * s] = 0
    path = folder / "chessboard.png"
    cv2.imwrite(str(path), img)
    return path, (squares_x + 2) * spec.square_m / 2.0, (squares_y + 2) * spec.square_m / 2.0


def _rot(axis: int, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _random_board_pose(scene: SimScene, config: SimCaptureConfig, rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray]:
    """World position and quaternion (x, y, z, w) of a board facing the camera, tilted at random."""
    _, extr = sim_camera_truth(scene)
    cam = scene.camera
    z = rng.uniform(*config.board_distance_m)
    half_v = z * math.tan(math.radians(cam.fov_deg) / 2.0)
    half_h = half_v * cam.width_px / cam.height_px
    # the board centre stays in the middle part of the image so that the whole board is visible
    centre_cam = np.array([rng.uniform(-0.35, 0.35) * half_h, rng.uniform(-0.3, 0.3) * half_v, z])
    tilt = math.radians(config.board_tilt_deg)
    facing = _rot(0, math.pi)  # board normal +z -> towards the camera (-z of the camera)
    r_cam_board = (_rot(0, rng.uniform(-tilt, tilt)) @ _rot(1, rng.uniform(-tilt, tilt))
                   @ facing @ _rot(2, math.radians(rng.uniform(-config.board_roll_deg, config.board_roll_deg))))
    r_world_cam = extr.R.T
    position = r_world_cam @ centre_cam + extr.camera_position_m
    quat = pin.Quaternion(r_world_cam @ r_cam_board).coeffs()  # x, y, z, w
    return position, np.asarray(quat)


def render_chessboard_views(scene: SimScene, n_views: int, rng: np.random.Generator,
                            config: SimCaptureConfig | None = None) -> list[np.ndarray]:
    """`n_views` RGB images of the chessboard at random poses in front of the scene's camera."""
    config = config or SimCaptureConfig()
    with tempfile.TemporaryDirectory() as tmp:
        path, hx, hy = _board_texture(config.board, config.texture_px_per_square, Path(tmp))
        board = scene.add_textured_quad(hx, hy, str(path))
    images = []
    for _ in range(n_views):
        position, quat = _random_board_pose(scene, config, rng)
        scene.set_body_pose(board, position, quat)
        images.append(scene.render())
    scene.set_body_pose(board, np.array([0.0, 0.0, -5.0]))  # out of sight for later renders
    return images


def marker_positions_m(scene: SimScene, q_rad: np.ndarray, config: SimCaptureConfig | None = None
                       ) -> np.ndarray:
    """Marker centres (N, 3) [m, base frame] by forward kinematics of the scene's arm model."""
    config = config or SimCaptureConfig()
    flange = flange_poses(scene.description, q_rad)
    offset = np.append(np.asarray(config.marker_offset_m, float), 1.0)
    return (flange @ offset)[:, :3]


def sample_marker_poses(scene: SimScene, n_poses: int, rng: np.random.Generator,
                        config: SimCaptureConfig | None = None) -> np.ndarray:
    """(n_poses, n_joints) random arm poses [rad]: all joints within the limits less a margin."""
    config = config or SimCaptureConfig()
    desc = scene.description
    return sample_joint_configurations(desc, n_poses, rng, joints=range(desc.n_joints),
                                       margin_rad=config.pose_margin_rad)


def render_marker_views(scene: SimScene, q_rad: np.ndarray, config: SimCaptureConfig | None = None
                        ) -> list[np.ndarray]:
    """One RGB image per arm pose in `q_rad` (N, n_joints), the marker ball at the end effector.

    The ball is placed where the simulated arm really carries it (pybullet's ee pose), which is
    what a marker bolted to a real flange does, whatever the model says.
    """
    config = config or SimCaptureConfig()
    marker = scene.add_visual_sphere(config.marker_radius_m, (*config.marker_rgb, 1.0))
    offset = np.asarray(config.marker_offset_m, float)
    images = []
    for q in np.atleast_2d(q_rad):
        scene.set_joint_positions(q)
        pos, quat = scene.ee_pose()
        rot = pin.Quaternion(quat[3], quat[0], quat[1], quat[2]).toRotationMatrix()
        scene.set_body_pose(marker, pos + rot @ offset)
        images.append(scene.render())
    scene.set_body_pose(marker, np.array([0.0, 0.0, -5.0]))
    scene.set_joint_positions(scene.description.home)
    return images
