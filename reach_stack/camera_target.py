"""The target from the camera: calibration files in, a tracked estimate out, the arm held while there is none.

`deploy --calibration DIR` reads `DIR/intrinsics.json` and `DIR/extrinsics.json` (`reach-stack calibrate camera`
and `calibrate extrinsics`; `DIR/kinematics.json` from `calibrate kinematics` is used when present), checked
against the arm's robot and camera (`load_camera_calibration`). A `CameraTargetWorld` wraps the arm's world:
each tick (`track`) it finds the target ball in a camera frame (`calibration.localisation`: colour blob, the
cone tangent to the ball fitted to its outline, the ball's known radius for the depth), feeds the filterpy
tracker, and `target_estimate()` returns the tracked estimate, never the placed target. `TargetGate` wraps the
decider (policy or IK supervisor): while the target is lost it commands a hold (nothing is sent) and says why;
otherwise the decider gets the estimate as its target. The IK fallback therefore reaches the estimate.

Why localisation reads 640x480 frames while the policy reads its own 84x84 ones: the policy's observation is
what it was trained on, and an 84x84 ball is 5-10 px across, so a pixel of its outline is 1-2 cm of depth at the
camera's 1.3-1.7 m. A 640x480 frame of the same camera (same pose and field of view) puts the ball at 25-40 px
radius: the outline fit then resolves the depth to a few millimetres. On the mock rig that frame is a second
render of the plant's camera (`World.record`); on a real arm it is the OpenCV frame at the camera's full
resolution, read before the policy's preprocessing shrinks it, and the intrinsics must be for that size.

Bad input, each refused with what to do, before anything moves where it can be: calibration files for another
camera or robot (`load_camera_calibration`); a given target the camera cannot see (`check_target_visible`); a
calibration that no longer matches, i.e. the tool marker seen more than `max_reprojection_px` from where the
calibration and the arm model project it (`CameraTargetWorld.check_calibration`). A target not found in a frame
is a miss: after `tracker.lost_after_misses` misses in a row it is LOST and the gate holds the arm. While the
tool is within `occlusion_radius_m` of the estimate the arm may cover part of the ball, and a part seen is a
biased outline (measured: the estimate drifts by 2 cm on the approach): the ball stands still during an
episode, so there the estimate from the clear views is held and frames are not read (OCCLUDED).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError, CalibrationFileError
from calibration.extrinsics import CameraExtrinsics
from calibration.files import load_extrinsics, load_intrinsics, load_kinematics
from calibration.intrinsics import CameraIntrinsics
from calibration.kinematic import calibrated_description
from calibration.localisation import (
    BackProjectionConfig,
    BlobDetectorConfig,
    TargetLocaliser,
    TargetTracker,
    TrackerConfig,
    TrackStatus,
    colour_mask,
)
from hal.arm import Arm
from hal.open_arm import OpenedArm
from policies.command import ArmView, Command, Commander, Seen, as_commander
from policies.policy import Policy
from reach_stack.errors import ReachError
from reach_stack.scene_objects import TargetLooks
from reach_stack.world import Distance, EePosition, World
from robots.description import RobotDescription
from robots.kinematics import Kinematics

INTRINSICS_FILE, EXTRINSICS_FILE, KINEMATICS_FILE = "intrinsics.json", "extrinsics.json", "kinematics.json"
LOCALISATION_SIZE_PX = (640, 480)
"""(width, height) of the frames localisation reads [px] (module docstring: why not the policy's 84x84)."""

TARGET_SOURCE = "camera"


class CalibrationMismatchError(ReachError):
    """The calibration does not match the camera as it is now (reprojection residual above the threshold)."""


@dataclass(frozen=True)
class CameraCalibration:
    """One camera's intrinsics and its pose relative to the robot's base, and the arm model to project the tool
    with (the nominal description, or the kinematically calibrated one where the folder has it)."""

    intrinsics: CameraIntrinsics
    extrinsics: CameraExtrinsics
    model: RobotDescription
    folder: Path
    kinematic: bool = False


def load_camera_calibration(folder: str | Path, model: RobotDescription, camera: str) -> CameraCalibration:
    """Read DIR/intrinsics.json and DIR/extrinsics.json (and DIR/kinematics.json when present), refusing files
    made for another camera than `camera` or another robot than `model`.

    Raises CalibrationFileError naming the file, what it was made for and what this arm has.
    """
    root = Path(folder)
    if not root.is_dir():
        raise CalibrationFileError(
            f"--calibration '{root}' is not a folder: make one with `reach-stack calibrate camera -o {root}/"
            f"{INTRINSICS_FILE}` and `reach-stack calibrate extrinsics -o {root}/{EXTRINSICS_FILE}`")
    try:
        intrinsics = load_intrinsics(root / INTRINSICS_FILE, camera=camera)
        extrinsics = load_extrinsics(root / EXTRINSICS_FILE, camera=camera, robot=model.name)
    except CalibrationFileError as exc:
        raise CalibrationFileError(f"{exc} (this arm is robot '{model.name}' with camera '{camera}')") from None
    if intrinsics.image_size != LOCALISATION_SIZE_PX:
        w, h = LOCALISATION_SIZE_PX
        raise CalibrationFileError(
            f"'{root / INTRINSICS_FILE}' is for {intrinsics.width_px}x{intrinsics.height_px} images; the target is "
            f"localised in {w}x{h} frames: calibrate the camera at {w}x{h}")
    kinematics_path = root / KINEMATICS_FILE
    arm_model, kinematic = model, False
    if kinematics_path.is_file():
        arm_model, kinematic = calibrated_description(model, load_kinematics(kinematics_path, model)), True
    return CameraCalibration(intrinsics, extrinsics, arm_model, root, kinematic)


def check_target_visible(calibration: CameraCalibration, target_m: np.ndarray, radius_m: float) -> None:
    """Raise ReachError when a target ball of `radius_m` at `target_m` [m] would not lie wholly in the calibrated
    camera's image (behind the camera, or past an edge): the camera could not localise it."""
    cam = calibration.extrinsics.to_camera(np.asarray(target_m, dtype=float))[0]
    where = f"target {np.round(target_m, 3).tolist()} m"
    if cam[2] <= radius_m:
        raise ReachError(f"the camera cannot see the {where}: it lies behind the camera; place it in view")
    px = calibration.extrinsics.project(np.asarray(target_m, dtype=float)[None], calibration.intrinsics)[0]
    margin = calibration.intrinsics.fx_px * radius_m / cam[2]
    w, h = calibration.intrinsics.image_size
    if not (margin <= px[0] <= w - 1 - margin and margin <= px[1] <= h - 1 - margin):
        raise ReachError(
            f"the camera cannot see the {where}: it projects to pixel ({px[0]:.0f}, {px[1]:.0f}), and the ball "
            f"({margin:.0f} px radius) must lie inside the {w}x{h} image; place it in view")


class TargetStatus(enum.Enum):
    """TRACKING: the estimate follows this tick's detection. COASTING: a miss or an outlier, the tracker's
    prediction stands in. OCCLUDED: the tool is close to it (the arm may cover part of it): the estimate is held,
    the frame not read. LOST: no estimate (never seen, or missed too often)."""

    TRACKING = "tracking"
    COASTING = "coasting"
    OCCLUDED = "occluded"
    LOST = "lost"


@dataclass(frozen=True)
class TargetFix:
    """One tick's target: status, estimate [m] (None when LOST), and why it is not TRACKING."""

    status: TargetStatus
    position_m: np.ndarray | None
    reason: str | None = None


@dataclass
class TargetEpisode:
    """What the camera gave over one episode: the tick statuses, the estimates at the first fix and at the end
    [m], the placed target where the world draws it (`truth_m`, None on a real arm), and the first loss."""

    truth_m: np.ndarray | None
    statuses: list[TargetStatus] = field(default_factory=list)
    first_estimate_m: np.ndarray | None = None
    final_estimate_m: np.ndarray | None = None
    lost_reason: str | None = None

    def count(self, status: TargetStatus) -> int:
        """Ticks with `status`."""
        return sum(s is status for s in self.statuses)

    @property
    def error_m(self) -> float | None:
        """Distance of the last estimate from the truth [m] (None without either)."""
        if self.truth_m is None or self.final_estimate_m is None:
            return None
        return float(np.linalg.norm(self.final_estimate_m - self.truth_m))

    @property
    def first_error_m(self) -> float | None:
        """Distance of the first estimate from the truth [m] (None without either)."""
        if self.truth_m is None or self.first_estimate_m is None:
            return None
        return float(np.linalg.norm(self.first_estimate_m - self.truth_m))

    def to_dict(self) -> dict[str, object]:
        """A JSON-ready summary (lengths in cm)."""
        def cm(x: float | None) -> float | None:
            return None if x is None else round(100 * x, 3)

        def pos(p: np.ndarray | None) -> list[float] | None:
            return None if p is None else np.round(p, 4).tolist()

        return {"estimate_m": pos(self.final_estimate_m), "truth_m": pos(self.truth_m),
                "error_cm": cm(self.error_m), "first_error_cm": cm(self.first_error_m),
                "ticks": len(self.statuses), "lost_ticks": self.count(TargetStatus.LOST),
                "occluded_ticks": self.count(TargetStatus.OCCLUDED),
                "coasting_ticks": self.count(TargetStatus.COASTING), "lost_reason": self.lost_reason}


@dataclass(frozen=True)
class CalibrationCheck:
    """The calibration checked against the camera: the tool marker's reprojection residual [px], or None and a
    note saying why it could not be checked."""

    residual_px: float | None
    note: str | None


@dataclass(frozen=True)
class CameraTargetConfig:
    """max_reprojection_px: the most the tool marker may lie from its projection before the calibration counts
    as no longer matching [px, 640x480]: a camera moved about 3 cm or turned 1 deg at 1.5 m; less would flag a
    matching calibration, whose marker centroid lies up to 8 px off where the wrist hides part of the ball.
    occlusion_radius_m: within this of the estimate the tool may hide the target [m].
    apparent_radius_factor: the ball's outline radius over its true radius (1 for a real ball; a render that
    draws spheres as polyhedra: `calibration.sim_capture.TINY_RENDERER_SPHERE_SILHOUETTE`).
    tracker: the filterpy tracker's settings (measurement noise: the outline fit's few millimetres)."""

    max_reprojection_px: float = 12.0
    occlusion_radius_m: float = 0.25
    apparent_radius_factor: float = 1.0
    tracker: TrackerConfig = field(default_factory=lambda: TrackerConfig(measurement_std_m=0.005))

    def __post_init__(self) -> None:
        for name in ("max_reprojection_px", "occlusion_radius_m", "apparent_radius_factor"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ReachError(f"CameraTargetConfig.{name} must be positive, got {value}")


Frames = Callable[[], np.ndarray]
"""() -> an RGB uint8 frame of the calibrated camera at LOCALISATION_SIZE_PX."""

TARGET_DETECTOR_OUTLINE_DEVIATION = 0.1
"""A ball whose outline leaves its ellipse by more than this fraction is partly hidden: not a measurement."""


def target_detector(looks: TargetLooks) -> BlobDetectorConfig:
    """The colour threshold of the target ball of `looks`, refusing partly hidden balls."""
    return BlobDetectorConfig(rgb=looks.rgba[:3], max_outline_deviation=TARGET_DETECTOR_OUTLINE_DEVIATION)


def target_localiser(calibration: CameraCalibration, looks: TargetLooks, apparent_radius_factor: float = 1.0
                     ) -> TargetLocaliser:
    """The localiser of the target ball of `looks` in the calibrated camera's frames: its outline's tangent cone
    ("sphere-outline") and its radius as it appears (`apparent_radius_factor` x the true radius)."""
    scene = BackProjectionConfig(sphere_radius_m=looks.radius_m * apparent_radius_factor)
    return TargetLocaliser(calibration.intrinsics, calibration.extrinsics, "sphere-outline", target_detector(looks),
                           scene)


class CameraTargetWorld:
    """A World whose target is what the camera sees (module docstring). Everything else is `inner`'s: the end
    effector, resets and recordings. `drawn`: `inner` draws the placed target in a simulator (sim, mock plant),
    so the placed target is the truth the estimate is scored against, and `inner`'s distance is the score;
    otherwise (a real arm) the distance is the model's end effector to the estimate."""

    def __init__(self, inner: World, arm: Arm, frames: Frames, calibration: CameraCalibration,
                 looks: TargetLooks, drawn: bool, config: CameraTargetConfig | None = None) -> None:
        self.inner = inner
        self.drawn = drawn
        self.config = config or CameraTargetConfig()
        self.calibration = calibration
        self.looks = looks
        self._arm = arm
        self._frames = frames
        self._kinematics = Kinematics(calibration.model)
        self._localiser = target_localiser(calibration, looks, self.config.apparent_radius_factor)
        self._tracker = TargetTracker(self.config.tracker)
        self._fix = TargetFix(TargetStatus.LOST, None, "no frame read yet")
        self._placed: np.ndarray | None = None
        self.episodes: list[TargetEpisode] = []
        self.calibration_check: CalibrationCheck | None = None

    # ------------------------------------------------------------------ the camera's target
    def track(self) -> TargetFix:
        """One tick: read a frame, localise the target, update the tracker; the fix is kept for
        `target_estimate` and the episode's record. Raises CalibrationError for a frame of another size
        than the intrinsics', hal CameraError from the camera."""
        state = self._tracker.state()
        if state.position_m is not None and self._tool_near(state.position_m):
            fix = TargetFix(TargetStatus.OCCLUDED, state.position_m, "the tool is close to the target: estimate held")
        else:
            located = self._localiser.locate(self._frames())
            state = self._tracker.update(None if located is None else located.position_m)
            fix = self._fix_of(state.status, state.position_m, state.misses, state.outlier)
        self._fix = fix
        if self.episodes:
            self._record(self.episodes[-1], fix)
        return fix

    def _fix_of(self, status: TrackStatus, position_m: np.ndarray | None, misses: int, outlier: bool) -> TargetFix:
        if status is TrackStatus.TRACKING:
            return TargetFix(TargetStatus.TRACKING, position_m)
        if status is TrackStatus.COASTING:
            why = "an outlier detection" if outlier else "not seen"
            return TargetFix(TargetStatus.COASTING, position_m, f"{why} ({misses} in a row): estimate predicted")
        if misses:
            return TargetFix(TargetStatus.LOST, None, f"the target was not seen for {misses} ticks in a row")
        return TargetFix(TargetStatus.LOST, None, "the camera does not see the target (hidden, out of view or "
                                                  "not the configured colour)")

    def _tool_near(self, estimate_m: np.ndarray) -> bool:
        tool = self._kinematics.fk_position(self._arm.read_state().positions_rad)
        return float(np.linalg.norm(tool - estimate_m)) < self.config.occlusion_radius_m

    def _record(self, episode: TargetEpisode, fix: TargetFix) -> None:
        episode.statuses.append(fix.status)
        if fix.position_m is not None:
            episode.final_estimate_m = fix.position_m.copy()
            if episode.first_estimate_m is None:
                episode.first_estimate_m = fix.position_m.copy()
        elif episode.lost_reason is None:
            episode.lost_reason = fix.reason

    @property
    def fix(self) -> TargetFix:
        """The last tick's fix."""
        return self._fix

    def check_calibration(self) -> CalibrationCheck:
        """The tool marker's reprojection residual [px]: the centroid of the marker-coloured pixels near where the
        calibration projects the model's tool point at the measured joints, against that projection. Raises
        CalibrationMismatchError above `max_reprojection_px`. Not checked (residual None, a note) where the rig
        has no marker or none of it shows near the tool (hidden by the wrist)."""
        if self.looks.marker_rgba is None:
            return CalibrationCheck(None, "not checked: the rig has no tool marker")
        cal = self.calibration
        tool = self._kinematics.fk_position(self._arm.read_state().positions_rad)
        expected = cal.extrinsics.project(tool[None], cal.intrinsics)[0]
        depth = float(cal.extrinsics.to_camera(tool)[0][2])
        window = 3.0 * cal.intrinsics.fx_px * self.looks.marker_radius_m / max(depth, 1e-6)
        window += self.config.max_reprojection_px
        mask = colour_mask(self._frames(), BlobDetectorConfig(rgb=self.looks.marker_rgba[:3]))
        ys, xs = np.nonzero(mask)
        near = np.hypot(xs - expected[0], ys - expected[1]) <= window
        if near.sum() < BlobDetectorConfig.min_area_px:
            if xs.size >= BlobDetectorConfig.min_area_px:
                raise CalibrationMismatchError(
                    f"the calibration in '{cal.folder}' no longer matches: the tool marker is seen, but not within "
                    f"{window:.0f} px of pixel ({expected[0]:.0f}, {expected[1]:.0f}) where the calibration puts it: "
                    "the camera moved since it was calibrated (recalibrate extrinsics); nothing was moved")
            return CalibrationCheck(None, "not checked: the tool marker is not visible at the arm's pose")
        seen = np.array([xs[near].mean(), ys[near].mean()])
        residual = float(np.linalg.norm(seen - expected))
        if residual > self.config.max_reprojection_px:
            model = "the kinematic calibration" if cal.kinematic else "the nominal model"
            raise CalibrationMismatchError(
                f"the calibration in '{cal.folder}' no longer matches: the tool marker is seen at pixel "
                f"({seen[0]:.0f}, {seen[1]:.0f}), {residual:.1f} px from where the calibration and {model} put it "
                f"(at most {self.config.max_reprojection_px:g} px): the camera moved since it was calibrated "
                "(recalibrate extrinsics), or the arm's links differ from the model (add "
                f"{KINEMATICS_FILE} from `reach-stack calibrate kinematics`); nothing was moved")
        return CalibrationCheck(residual, None)

    def score_against(self, truth_m: np.ndarray | None) -> None:
        """The last episode's true target [m] from outside a world that does not draw it (a stand-in arm's
        simulator truth, read after the episode: `deploy --score-truth`), for its localisation error."""
        if self.episodes and not self.drawn:
            self.episodes[-1].truth_m = None if truth_m is None else np.asarray(truth_m, dtype=float).reshape(3).copy()

    # ------------------------------------------------------------------ the World protocol
    def place_target(self, target_m: np.ndarray) -> None:
        """Place the target where `inner` draws it (a simulated plant; a real arm's is where the user put it) and
        start the episode's record; the estimate is forgotten until the camera finds it."""
        self.inner.place_target(target_m)
        self._placed = np.asarray(target_m, dtype=float).reshape(3).copy()
        self._tracker.reset()
        self._fix = TargetFix(TargetStatus.LOST, None, "not looked for yet")
        self.episodes.append(TargetEpisode(self._placed if self.drawn else None))

    def target_estimate(self) -> np.ndarray:
        """The tracked estimate [m]; NaN (3,) while there is none (LOST: the gate holds the arm)."""
        return self._fix.position_m.copy() if self._fix.position_m is not None else np.full(3, np.nan)

    def reset_pose(self, home_rad: np.ndarray) -> None:
        """`inner`'s reset, then a first look for the target from there (HalError, CameraError)."""
        self.inner.reset_pose(home_rad)
        self.track()

    def ee_position(self) -> EePosition:
        """`inner`'s end effector."""
        return self.inner.ee_position()

    def distance(self) -> Distance:
        """`inner`'s distance where it draws the target (the simulator's truth: the score), else the model's end
        effector to the estimate [m] (NaN without one)."""
        if self.drawn:
            return self.inner.distance()
        return Distance(float(np.linalg.norm(self.inner.ee_position().position_m - self.target_estimate())), False)

    def true_ee_position(self) -> np.ndarray | None:
        """`inner`'s ground truth."""
        return self.inner.true_ee_position()

    def true_distance_m(self) -> float | None:
        """`inner`'s ground truth."""
        return self.inner.true_distance_m()

    def record(self, width_px: int, height_px: int) -> np.ndarray | None:
        """`inner`'s recording view."""
        return self.inner.record(width_px, height_px)


class TargetGate:
    """A Commander around the decider: each tick the camera world tracks the target; while it is LOST the arm
    holds (source "target", the reason says why), else the decider commands with the estimate as its target."""

    def __init__(self, decider: Policy | Commander, world: CameraTargetWorld) -> None:
        self.decider = as_commander(decider)
        self.world = world

    def command(self, seen: Seen, arm: ArmView, target_m: np.ndarray | None) -> Command:
        """The decider's command for the tracked estimate, or a hold while the target is lost."""
        fix = self.world.track()
        if fix.position_m is None:
            return Command.hold(f"target lost: {fix.reason}", source="target")
        return self.decider.command(seen, arm, fix.position_m)

    def reset(self) -> None:
        """Reset the decider."""
        self.decider.reset()


def localisation_frames(opened: OpenedArm, world: World) -> Frames:
    """Frames to localise in: a LOCALISATION_SIZE_PX render of the simulated camera where there is a plant (the
    same camera as the policy's), else the arm's own camera at its full resolution."""
    w, h = LOCALISATION_SIZE_PX
    if opened.plant is not None:
        def render() -> np.ndarray:
            frame = world.record(w, h)
            if frame is None:  # a world over a plant always renders
                raise CalibrationError("the simulated world gave no frame to localise the target in")
            return frame
        return render
    return lambda: opened.arm.camera.read().image


def arm_camera_name(opened: OpenedArm, camera: str | None) -> str:
    """The identity calibration files must name for this arm's camera: the simulated camera's
    (`calibration.sim_capture.camera_name`) where there is a plant, else the `--camera` source as given.
    Raises ReachError for a real arm without one."""
    if opened.plant is not None:
        from calibration.sim_capture import camera_name

        return camera_name(opened.plant)
    if camera is None:
        raise ReachError("--calibration on a real arm needs --camera (the calibration files name that camera)")
    return camera


def apparent_radius_factor(opened: OpenedArm) -> float:
    """The target ball's outline radius over its true radius: the renderer's where the camera is simulated."""
    if opened.plant is not None:
        from calibration.sim_capture import TINY_RENDERER_SPHERE_SILHOUETTE

        return TINY_RENDERER_SPHERE_SILHOUETTE
    return 1.0


def camera_target_world(opened: OpenedArm, world: World, calibration_dir: str | Path, camera: str | None,
                        looks: TargetLooks, max_reprojection_px: float = CameraTargetConfig.max_reprojection_px
                        ) -> CameraTargetWorld:
    """The camera-target world over an opened arm and its world, its calibration read from `calibration_dir`
    and checked against the arm (CalibrationFileError, CalibrationMismatchError; nothing moves)."""
    calibration = load_camera_calibration(calibration_dir, opened.arm.description, arm_camera_name(opened, camera))
    config = CameraTargetConfig(max_reprojection_px=max_reprojection_px,
                                apparent_radius_factor=apparent_radius_factor(opened))
    target_world = CameraTargetWorld(world, opened.arm, localisation_frames(opened, world), calibration, looks,
                                     opened.plant is not None, config)
    target_world.calibration_check = target_world.check_calibration()
    return target_world


@dataclass(frozen=True)
class CameraTargetSpec:
    """What `deploy --calibration` asks for: the calibration folder, the real arm's camera identity (`--camera`;
    a simulated camera names itself) and the calibration check's threshold [px]."""

    folder: Path
    camera: str | None = None
    max_reprojection_px: float = CameraTargetConfig.max_reprojection_px


def open_camera_target(opened: OpenedArm, world: World, spec: CameraTargetSpec, rig: str) -> CameraTargetWorld:
    """`camera_target_world` for a deployment: the target looks are those the world draws (a simulated plant),
    else the policy's rig's (a real arm's physical target)."""
    from reach_stack.scene_objects import rig_looks
    from reach_stack.world import SimWorld

    looks = world.bodies.looks if isinstance(world, SimWorld) else rig_looks(rig)
    return camera_target_world(opened, world, spec.folder, spec.camera, looks, spec.max_reprojection_px)


def target_summary(world: CameraTargetWorld) -> dict[str, object]:
    """The deploy JSON's account of the camera's target: the check, per-episode records and, where the world
    draws the target or a stand-in's truth scores it, the localisation error's median and p90 over the episodes
    with an estimate [cm]."""
    errors = [e.error_m for e in world.episodes if e.error_m is not None]
    against = ("the simulator's target (truth)" if world.drawn
               else "the stand-in's target (--score-truth)" if errors else None)
    check = world.calibration_check
    return {
        "calibration": str(world.calibration.folder),
        "calibration_check": None if check is None else {
            "reprojection_px": None if check.residual_px is None else round(check.residual_px, 2),
            "max_px": world.config.max_reprojection_px, "note": check.note},
        "episodes": [e.to_dict() for e in world.episodes],
        "lost_episodes": sum(e.count(TargetStatus.LOST) > 0 for e in world.episodes),
        "error_cm_median": round(100 * float(np.median(errors)), 3) if errors else None,
        "error_cm_p90": round(100 * float(np.percentile(errors, 90)), 3) if errors else None,
        "error_against": against,
    }
