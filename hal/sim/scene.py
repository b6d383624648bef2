"""The pybullet world of the sim backend: one arm, a floor, a fixed camera, and visual-only props.

DIRECT mode (no GUI), TinyRenderer, no shadows and no segmentation mask, and the floor drawn once
per camera as a backdrop (hal.sim.backdrop), so an 84x84 frame of primitive shapes costs under a
millisecond. The scene is also the "plant"
of the mock CAN arm: `set_joint_positions()` + `render()` is all the mock needs. Props are generic shapes
(spheres, discs, textured quads) that the layers above place and give a meaning; one may follow the tool
point (`follow_ee`).
Lengths in metres, angles in radians.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hal.camera import ImageWindow
from hal.errors import HalError
from hal.sim.backdrop import FloorBackdrop, camera_image
from hal.sim.lighting import LightConfig, Vec3
from hal.sim.quiet import connect_direct, disconnect, p
from robots.description import RobotDescription
from robots.urdf import to_urdf, urdf_file
from robots.workspace import ee_positions, reach_m

RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class CameraConfig:
    """A pinhole camera. `eye_m`/`look_at_m` None: framed from the robot's reach."""

    width_px: int = 84
    height_px: int = 84
    eye_m: Vec3 | None = None
    look_at_m: Vec3 | None = None
    up: Vec3 = (0.0, 0.0, 1.0)
    fov_deg: float = 45.0
    near_m: float = 0.05
    far_m: float = 8.0


@dataclass(frozen=True)
class PropGeometry:
    """A prop's visual shape as the scene holds it: `kind` ("sphere", "cylinder", "box" or "mesh"), `size_m`
    (sphere: radius; cylinder: length along its axis, radius; box: full extents) [m], the body's position [m]
    and orientation (x, y, z, w), and its colour."""

    kind: str
    size_m: tuple[float, ...]
    position_m: np.ndarray
    orientation_xyzw: tuple[float, float, float, float]
    rgba: RGBA


_GEOMETRY_KINDS = {p.GEOM_SPHERE: "sphere", p.GEOM_CYLINDER: "cylinder", p.GEOM_BOX: "box", p.GEOM_MESH: "mesh"}


@dataclass(frozen=True)
class SceneConfig:
    """What is in the world besides the arm, and how it looks."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    light: LightConfig = field(default_factory=LightConfig)
    robot_rgba: RGBA | None = (0.25, 0.3, 0.45, 1.0)
    floor_rgba: RGBA = (0.42, 0.42, 0.42, 1.0)
    floor_half_extent_m: float = 2.5
    # draw the floor once per camera, light and colour (hal.sim.backdrop: the same frames, each in half
    # the time); False draws it in every frame, the reference the backdrop is tested against
    floor_backdrop: bool = True
    gravity_m_s2: float = 9.81
    solver_iterations: int = 50
    physics_substeps: int = 4


def default_camera_pose(desc: RobotDescription) -> tuple[Vec3, Vec3]:
    """Eye and look-at points [m]: the description's own camera, else a framing scaled by its reach.

    The framing looks at a point between the base axis and the home end-effector position,
    from the front-right and above, at 1.8 reaches (`robots.workspace.reach_m`): the policy's target
    region (joint offsets around home) fills most of an 84x84 frame (about pixels 10..70 on both axes
    for the catalogue arms) and the oblique view gives depth cues (height over the floor, position
    relative to the arm). Every arm without a camera of its own gets this rule, the catalogue arms
    (and their scaled variants) included, so their frames are those their policies were trained on.
    """
    if desc.camera is not None:
        return desc.camera.eye_m, desc.camera.look_at_m
    reach = reach_m(desc)
    home_ee = ee_positions(desc, desc.home[None])[0]
    look_at = np.array([0.75 * home_ee[0], 0.6 * home_ee[1], home_ee[2]])
    direction = np.array([1.2, -1.0, 1.0]) / np.linalg.norm([1.2, -1.0, 1.0])
    eye = look_at + 1.8 * reach * direction
    return tuple(float(x) for x in eye), tuple(float(x) for x in look_at)


def camera_matrices(camera: CameraConfig, eye_m: Vec3, look_at_m: Vec3) -> tuple[list[float], list[float]]:
    """pybullet's view and projection matrices (column-major 4x4, OpenGL) of `camera` at `eye_m` looking at
    `look_at_m`; pure math, no physics client needed."""
    view = p.computeViewMatrix(list(eye_m), list(look_at_m), list(camera.up))
    projection = p.computeProjectionMatrixFOV(camera.fov_deg, camera.width_px / camera.height_px,
                                              camera.near_m, camera.far_m)
    return list(view), list(projection)


def turned_camera(camera: CameraConfig, shift_m: Sequence[float], turn_rad: Sequence[float]) -> CameraConfig:
    """`camera` (with its eye_m and look_at_m given) moved by `shift_m` [m] along the world axes and turned by
    (yaw, pitch, roll) `turn_rad` [rad]: yaw about the world z axis, pitch about the camera's right axis, roll
    about its viewing direction, all through the moved eye. The look-at point stays at the same distance.

    Raises HalError for a camera without a pose or one that looks straight up or down (no right axis).
    """
    if camera.eye_m is None or camera.look_at_m is None:
        raise HalError("turned_camera needs a camera with eye_m and look_at_m (SimScene.camera has them)")
    eye, look = np.asarray(camera.eye_m, dtype=float), np.asarray(camera.look_at_m, dtype=float)
    up = np.asarray(camera.up, dtype=float)
    forward = look - eye
    distance = float(np.linalg.norm(forward))
    forward /= distance
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise HalError(f"the camera looks along its up vector {camera.up}: it has no right axis to pitch about")
    yaw, pitch, roll = (float(a) for a in turn_rad)
    turn = _rotation(np.array([0.0, 0.0, 1.0]), yaw) @ _rotation(right / np.linalg.norm(right), pitch)
    forward = turn @ forward
    up = _rotation(forward, roll) @ (turn @ up)
    new_eye = eye + np.asarray(shift_m, dtype=float)
    return replace(camera, eye_m=_vec3(new_eye), look_at_m=_vec3(new_eye + distance * forward), up=_vec3(up))


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """The rotation matrix by `angle_rad` about the unit vector `axis` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)


def _vec3(v: np.ndarray) -> Vec3:
    return float(v[0]), float(v[1]), float(v[2])


def project_point(view: list[float], projection: list[float], point_m: np.ndarray) -> np.ndarray | None:
    """Normalised device coordinates (x, y, depth; each in [-1, 1] when in view) of a world point [m], or
    None for a point behind the camera."""
    clip = np.reshape(projection, (4, 4)).T @ np.reshape(view, (4, 4)).T @ np.append(point_m, 1.0)
    if clip[3] <= 0:
        return None
    return clip[:3] / clip[3]


def window_projection(projection: list[float], window: ImageWindow) -> list[float]:
    """The projection matrix (pybullet's column-major 16 floats) that shows only `window` of `projection`'s
    view: normalised device coordinates shifted by the window's centre and scaled by 1 / half, i.e. an
    off-centre, narrower frustum from the same eye, the same picture as cropping that window of a larger
    render."""
    window = window.clamped()
    scale = 1.0 / window.half
    zoom = np.array([[scale, 0.0, 0.0, -window.centre_x * scale],
                     [0.0, scale, 0.0, -window.centre_y * scale],
                     [0.0, 0.0, 1.0, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])
    return list((zoom @ np.reshape(projection, (4, 4)).T).T.reshape(-1))


def camera_view_problem(camera: CameraConfig, eye_m: Vec3, look_at_m: Vec3, point_m: np.ndarray) -> str | None:
    """Why the camera does not see `point_m` [m] (behind it, outside the field of view, nearer than near_m or
    beyond far_m), or None when the point projects into the image."""
    ndc = project_point(*camera_matrices(camera, eye_m, look_at_m), np.asarray(point_m, dtype=float))
    if ndc is None:
        return "it lies behind the camera"
    if abs(ndc[0]) > 1 or abs(ndc[1]) > 1:
        return (f"it lies outside the {camera.fov_deg:g} deg field of view (image coordinates "
                f"{ndc[0]:+.2f}, {ndc[1]:+.2f}; the image spans -1..1)")
    if not -1 <= ndc[2] <= 1:
        return f"it lies nearer than {camera.near_m:g} m or beyond {camera.far_m:g} m"
    return None


def check_camera_sees_home(desc: RobotDescription, camera: CameraConfig | None = None) -> None:
    """Raise HalError, naming the camera pose and what to change, when the scene camera of `desc` (its own
    camera, else the reach framing; `camera` sets the image and lens) does not see the end effector at home."""
    camera = camera or CameraConfig()
    eye, look_at = camera.eye_m, camera.look_at_m
    if eye is None or look_at is None:
        d_eye, d_look = default_camera_pose(desc)
        eye, look_at = eye or d_eye, look_at or d_look
    home_ee = ee_positions(desc, desc.home[None])[0]
    problem = camera_view_problem(camera, eye, look_at, home_ee)
    if problem is None:
        return
    fix = ("move the [camera] eye_m / look_at_m of its config so the tool is in view (or leave [camera] out to "
           "frame the arm from its reach)" if desc.camera is not None
           else "give the scene a camera that looks at the arm")
    raise HalError(
        f"robot '{desc.name}': the camera at {_fmt(eye)} looking at {_fmt(look_at)} does not see the end "
        f"effector '{desc.ee_frame}' at home {_fmt(home_ee)}: {problem}; {fix} ({desc.source})"
    )


def _fmt(point: Vec3 | np.ndarray) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in point) + ") m"


class SimScene:
    """A pybullet client holding one arm, a floor, a camera and visual-only props."""

    def __init__(self, description: RobotDescription, config: SceneConfig | None = None) -> None:
        self.config = config or SceneConfig()
        self.description = description
        self._client = connect_direct()
        if self._client < 0:
            raise HalError("pybullet could not start a DIRECT client")
        p.setGravity(0, 0, -self.config.gravity_m_s2, physicsClientId=self._client)
        # sub-steps: the position servos then hold the arm against gravity to ~0.1 mrad (1.5 without)
        p.setPhysicsEngineParameter(numSolverIterations=self.config.solver_iterations,
                                    numSubSteps=self.config.physics_substeps, physicsClientId=self._client)
        self._backdrop = (FloorBackdrop(self.config.floor_half_extent_m, self.config.floor_rgba)
                          if self.config.floor_backdrop else None)
        self._floor = self._make_floor()
        self._robot = -1
        self._scratch: Path | None = None  # folder of the arm URDFs `swap_arm` writes (made at its first call)
        self._swaps = 0
        self._load_robot(description)
        self._ee_followers: list[int] = []
        self._view: list[float] = []
        self._projection: list[float] = []
        self.set_camera(self.config.camera)
        problem = camera_view_problem(self.camera, self.camera.eye_m, self.camera.look_at_m, self.ee_position())
        if problem is not None:
            self.close()
            check_camera_sees_home(description, self.config.camera)  # the message, from the description
            raise HalError(f"the scene camera does not see the end effector of '{description.name}' at home: "
                           f"{problem}")

    # ------------------------------------------------------------------ building
    def _make_floor(self) -> int:
        half = self.config.floor_half_extent_m
        extents = [half, half, 0.01]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=extents, physicsClientId=self._client)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=extents, rgbaColor=self._drawn_floor_rgba(self.config.floor_rgba),
            physicsClientId=self._client,
        )
        return p.createMultiBody(0, col, vis, basePosition=[0, 0, -0.01], physicsClientId=self._client)

    def _drawn_floor_rgba(self, rgba: RGBA) -> list[float]:
        """The colour the scene's own floor is drawn in: invisible (alpha 0, which TinyRenderer skips) when
        the backdrop draws it. A body without a visual shape would be drawn from its collision shape."""
        return [*rgba[:3], 0.0] if self._backdrop is not None else list(rgba)

    def _load_robot(self, description: RobotDescription, urdf_path: Path | None = None) -> None:
        """Load `description` as the scene's arm (from `urdf_path`, else the shared URDF cache)."""
        if self._robot >= 0:
            p.removeBody(self._robot, physicsClientId=self._client)
        self.description = description
        self._robot = p.loadURDF(
            str(urdf_path or urdf_file(description)), useFixedBase=True, physicsClientId=self._client,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
        )
        names = {}
        ee_index = -1
        for j in range(p.getNumJoints(self._robot, physicsClientId=self._client)):
            info = p.getJointInfo(self._robot, j, physicsClientId=self._client)
            names[info[1].decode()] = j
            if info[12].decode() == description.ee_frame:
                ee_index = j
        missing = [n for n in description.joint_names if n not in names]
        if missing or ee_index < 0:
            raise HalError(
                f"URDF of '{description.name}' lacks joints {missing} or ee link '{description.ee_frame}'"
            )
        self._joint_ids = [names[n] for n in description.joint_names]
        self._ee_index = ee_index
        for j in self._joint_ids:  # disable the default velocity motors: we drive explicitly
            p.setJointMotorControl2(self._robot, j, p.VELOCITY_CONTROL, force=0, physicsClientId=self._client)
        if self.config.robot_rgba is not None:
            self.set_robot_color(self.config.robot_rgba)
        self.set_joint_positions(description.home)

    def rebuild(self, description: RobotDescription) -> None:
        """Swap in another arm (e.g. a scaled one), keeping floor and props; a camera without a pose of its own
        is framed anew from the new arm's reach (`default_camera_pose`, ~70 ms)."""
        self._load_robot(description)
        if self.config.camera.eye_m is None:
            self.set_camera(self.config.camera)

    def swap_arm(self, description: RobotDescription) -> None:
        """Swap in another arm of the same joints (a domain-randomised one), at home, keeping floor, props and
        the camera where it is, as a real camera stays when the arm changes. About 15 ms of CPU for the
        catalogue arms (URDF text 5, load ~10; AMD EPYC): its URDF goes to a scratch file of this scene,
        removed once loaded, not to the shared cache, so a run that swaps every episode leaves no file per
        arm behind. pybullet keeps ~30 kB per swap.

        Raises HalError for an arm with other joints, RobotConfigError for a description without DH rows.
        """
        if description.joint_names != self.description.joint_names:
            raise HalError(f"swap_arm needs an arm with the joints {list(self.description.joint_names)}, got "
                           f"{list(description.joint_names)} ('{description.name}')")
        if self._scratch is None:
            self._scratch = Path(tempfile.mkdtemp(prefix="reach_stack_arm_"))
        self._swaps += 1
        # a new name each time: pybullet keeps a file it has loaded by its path and would load the old arm again
        path = self._scratch / f"arm-{self._swaps}.urdf"
        path.write_text(to_urdf(description), encoding="utf-8")  # read back at once: no fsync, no atomic rename
        try:
            self._load_robot(description, path)
        finally:
            path.unlink(missing_ok=True)

    # ------------------------------------------------------------------ joints
    def set_joint_positions(self, q_rad: np.ndarray) -> None:
        """Teleport the joints to `q_rad` with zero velocity (kinematic path)."""
        for j, q in zip(self._joint_ids, np.asarray(q_rad, dtype=float), strict=True):
            p.resetJointState(self._robot, j, float(q), 0.0, physicsClientId=self._client)

    def set_position_targets(self, q_rad: np.ndarray, qd_rad_s: np.ndarray, force_n_m: float = 500.0) -> None:
        """Position-control set-points for the dynamic path (applied at the next `step()`)."""
        p.setJointMotorControlArray(
            self._robot, self._joint_ids, p.POSITION_CONTROL,
            targetPositions=[float(x) for x in q_rad], targetVelocities=[float(x) for x in qd_rad_s],
            forces=[force_n_m] * len(self._joint_ids),
            # stiff servo: pybullet's default gain (0.1) leaves a gravity sag of mrad at the wrist
            positionGains=[1.0] * len(self._joint_ids), velocityGains=[1.0] * len(self._joint_ids),
            physicsClientId=self._client,
        )

    def step(self, dt_s: float) -> None:
        """Advance the physics by `dt_s` seconds."""
        p.setTimeStep(dt_s, physicsClientId=self._client)
        p.stepSimulation(physicsClientId=self._client)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured joint positions [rad] and velocities [rad/s]."""
        states = p.getJointStates(self._robot, self._joint_ids, physicsClientId=self._client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    # ------------------------------------------------------------------ privileged (sim-only)
    def ee_position(self) -> np.ndarray:
        """End-effector position in the world [m] (privileged: the sim knows it exactly)."""
        state = p.getLinkState(
            self._robot, self._ee_index, computeForwardKinematics=True, physicsClientId=self._client
        )
        return np.array(state[4])

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position [m] and orientation quaternion (x, y, z, w) in the world (privileged)."""
        state = p.getLinkState(
            self._robot, self._ee_index, computeForwardKinematics=True, physicsClientId=self._client
        )
        return np.array(state[4]), np.array(state[5])

    # ------------------------------------------------------------------ props (visual-only bodies)
    def add_textured_quad(self, half_width_m: float, half_height_m: float, texture_path: str) -> int:
        """A visual-only flat rectangle in its body's x-y plane (normal +z), the whole image
        `texture_path` stretched over it (u along +x, v along +y). Returns the body id."""
        hx, hy = float(half_width_m), float(half_height_m)
        vis = p.createVisualShape(
            p.GEOM_MESH, vertices=[[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]],
            indices=[0, 1, 2, 0, 2, 3], uvs=[[0, 0], [1, 0], [1, 1], [0, 1]], normals=[[0, 0, 1]] * 4,
            rgbaColor=[1, 1, 1, 1], physicsClientId=self._client,
        )
        body = p.createMultiBody(0, -1, vis, basePosition=[0, 0, -1], physicsClientId=self._client)
        texture = p.loadTexture(str(texture_path), physicsClientId=self._client)
        if texture < 0:
            raise HalError(f"pybullet could not load the texture '{texture_path}' (use a PNG file)")
        p.changeVisualShape(body, -1, textureUniqueId=texture, physicsClientId=self._client)
        return body

    def add_visual_sphere(self, radius_m: float, rgba: RGBA) -> int:
        """A visual-only sphere (no collision); returns the body id."""
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=float(radius_m), rgbaColor=list(rgba),
                                  physicsClientId=self._client)
        return p.createMultiBody(0, -1, vis, basePosition=[0, 0, -1], physicsClientId=self._client)

    def add_visual_disc(self, radius_m: float, thickness_m: float, rgba: RGBA) -> int:
        """A visual-only flat cylinder (axis +z, `thickness_m` tall, centred on its body's origin); returns the
        body id."""
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=float(radius_m), length=float(thickness_m),
                                  rgbaColor=list(rgba), physicsClientId=self._client)
        return p.createMultiBody(0, -1, vis, basePosition=[0, 0, -1], physicsClientId=self._client)

    def follow_ee(self, body: int) -> None:
        """Keep a body made by `add_*` at the tool point: it is moved there before every render."""
        self._ee_followers.append(body)

    def set_body_color(self, body: int, rgba: RGBA) -> None:
        """Colour a body made by `add_*`."""
        p.changeVisualShape(body, -1, rgbaColor=list(rgba), physicsClientId=self._client)

    def remove_body(self, body: int) -> None:
        """Remove a body made by `add_*` (it no longer follows the tool point either)."""
        if body in self._ee_followers:
            self._ee_followers.remove(body)
        p.removeBody(body, physicsClientId=self._client)

    def set_body_pose(self, body: int, position_m: np.ndarray,
                      orientation_xyzw: np.ndarray | tuple[float, ...] = (0.0, 0.0, 0.0, 1.0)) -> None:
        """Place a body made by `add_*` (position [m], quaternion x, y, z, w)."""
        p.resetBasePositionAndOrientation(
            body, [float(x) for x in position_m], [float(x) for x in orientation_xyzw],
            physicsClientId=self._client,
        )

    def prop_geometry(self, body: int) -> PropGeometry:
        """The visual shape, pose and colour of a body made by `add_*`. Raises HalError for a body without one."""
        shapes = p.getVisualShapeData(body, physicsClientId=self._client)
        if not shapes:
            raise HalError(f"body {body} has no visual shape: props are made by SimScene.add_*")
        _, _, kind, size, _, _, _, rgba, *_ = shapes[0]
        position, orientation = p.getBasePositionAndOrientation(body, physicsClientId=self._client)
        n_sizes = {p.GEOM_SPHERE: 1, p.GEOM_CYLINDER: 2}.get(kind, 3)
        return PropGeometry(_GEOMETRY_KINDS.get(kind, str(kind)), tuple(float(v) for v in size[:n_sizes]),
                            np.array(position), tuple(float(v) for v in orientation),
                            tuple(float(v) for v in rgba))

    # ------------------------------------------------------------------ camera and looks
    def set_camera(self, camera: CameraConfig) -> None:
        """Set the camera (pose derived from the arm's reach where not given)."""
        eye, look_at = camera.eye_m, camera.look_at_m
        if eye is None or look_at is None:
            d_eye, d_look = default_camera_pose(self.description)
            eye, look_at = eye or d_eye, look_at or d_look
        self.camera = replace(camera, eye_m=tuple(eye), look_at_m=tuple(look_at))
        self._view = p.computeViewMatrix(list(eye), list(look_at), list(camera.up), physicsClientId=self._client)
        self._projection = p.computeProjectionMatrixFOV(
            camera.fov_deg, camera.width_px / camera.height_px, camera.near_m, camera.far_m,
            physicsClientId=self._client,
        )

    def jitter_camera(self, rng: np.random.Generator, eye_std_m: float = 0.02, look_std_m: float = 0.02) -> None:
        """Randomise the camera pose around the configured one (domain randomisation)."""
        base_eye, base_look = default_camera_pose(self.description)
        eye = np.asarray(self.config.camera.eye_m or base_eye) + rng.normal(0, eye_std_m, 3)
        look = np.asarray(self.config.camera.look_at_m or base_look) + rng.normal(0, look_std_m, 3)
        self.set_camera(replace(self.config.camera, eye_m=tuple(eye), look_at_m=tuple(look)))

    def set_robot_color(self, rgba: RGBA) -> None:
        """Colour every link of the arm."""
        for link in range(-1, p.getNumJoints(self._robot, physicsClientId=self._client)):
            p.changeVisualShape(self._robot, link, rgbaColor=list(rgba), physicsClientId=self._client)

    def set_floor_color(self, rgba: RGBA) -> None:
        """Colour the floor."""
        if self._backdrop is not None:
            self._backdrop.set_color(rgba)
        p.changeVisualShape(self._floor, -1, rgbaColor=self._drawn_floor_rgba(rgba), physicsClientId=self._client)

    def set_light(self, light: LightConfig) -> None:
        """Replace the light used by the next renders."""
        self.config = replace(self.config, light=light)

    def render(self, width_px: int | None = None, height_px: int | None = None,
               window: ImageWindow | None = None) -> np.ndarray:
        """What the camera sees: H x W x 3 uint8 RGB (TinyRenderer, no shadow, no mask). With `window`, that
        part of the (square) camera's view, rendered at the same size (`window_projection`)."""
        cam = self.camera
        w, h = width_px or cam.width_px, height_px or cam.height_px
        projection = self._projection
        if (w, h) != (cam.width_px, cam.height_px):
            projection = p.computeProjectionMatrixFOV(
                cam.fov_deg, w / h, cam.near_m, cam.far_m, physicsClientId=self._client
            )
        if window is not None:
            projection = window_projection(projection, window)
        if self._ee_followers:
            ee = self.ee_position()
            for body in self._ee_followers:
                self.set_body_pose(body, ee)
        light = self.config.light
        rgb, depth = camera_image(self._client, w, h, self._view, projection, light)
        if self._backdrop is None:
            return rgb.copy()
        return self._backdrop.composite(rgb, depth, self._view, projection, light)

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        backdrop = getattr(self, "_backdrop", None)  # absent when the constructor failed before it
        if backdrop is not None:
            backdrop.close()
        if self._client >= 0:
            disconnect(self._client)
            self._client = -1
        scratch = getattr(self, "_scratch", None)  # absent when the constructor failed before it
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
            self._scratch = None

    def __del__(self) -> None:  # best effort: pybullet clients are process resources
        with contextlib.suppress(Exception):  # interpreter shutdown may have torn pybullet down
            self.close()
