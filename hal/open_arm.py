"""`open_arm(description, spec)`: one factory for every backend, as `can.Bus(interface=...)` is for buses.

An `ArmSpec` says which arm to open: the pybullet simulation (`sim`), or a CAN arm (`can`), real or with
simulated motors on a virtual bus (`mock`). The application never names a backend class; what it needs
beyond the `hal.Arm` front comes back typed in `OpenedArm`: the simulated world the arm moves in where
there is one (sim and mock), so the task layer can place and score its targets there.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hal.arm import MOTION_MODES, Arm, ArmConfig, ArmFront
from hal.camera import Camera
from hal.can.arm import CanArmConfig, validate_fd
from hal.can.cia402.arm import Cia402ArmConfig
from hal.can.counters import Counters
from hal.errors import ArmSpecError
from hal.process_arm import ProcessArm
from hal.sim.scene import CameraConfig, SimScene, default_camera_pose, turned_camera
from robots.description import CameraPose, RobotDescription, scaled

if TYPE_CHECKING:
    from hal.can.cia402.mock import MockCia402CanArm
    from hal.can.mock import MockCanArm

BACKENDS = ("can", "sim")
PROTOCOLS = ("mit", "cia402")
"""The protocols a CAN arm speaks: the MIT actuator protocol, or CiA 402 servo drives over CANopen."""
MAX_CAMERA_SHIFT_M = 0.25  # a simulated plant camera's offset from the setup: beyond it the arm leaves the frame
MAX_CAMERA_TURN_DEG = 15.0
MOCK_FEEDBACK_TIMEOUT_S = 0.5
"""The mock motors share the CPU with the renderer and the policy: a loaded machine can stall their threads
for a tenth of a second, so a simulated CAN arm watches its feedback with this looser timeout [s]."""


@dataclass(frozen=True)
class ArmSpec:
    """Which arm to open and how.

    backend: "sim" (pybullet, physics path) or "can" (python-can). mock: a CAN arm of simulated motors
    on a private virtual bus behind a pybullet plant. interface / channel / bitrate: the python-can bus
    (None: python-can's own configuration, e.g. ~/.canrc; "virtual" with mock). codec: the motors' MIT
    frame layout (None: the joint map's). protocol: "mit" (MIT actuator frames) or "cia402" (CiA 402
    drives over CANopen; units from their EDS). joint_map: the calibration file (motor or node ids,
    directions, gear ratios, zero offsets; for cia402 a hal.can.cia402 joint map); needed on a real arm.
    link_scale: the simulated arm's links x this (sim and mock; the model and the camera stay nominal:
    `plant_description`). camera_shift_m [m] (x, y, z) and camera_turn_deg [deg] (yaw, pitch): the simulated
    plant's camera moved and turned from where the model's setup puts it (sim and mock; a camera knocked off
    its calibration). camera: a real
    arm's OpenCV source (index, file or URL).
    control_process: run a real CAN arm's control loop (front, driver threads) in a process of its own
    (hal.process_arm.ProcessArm), so that inference, rendering and the camera in this process cannot hold
    it up. realtime_priority: SCHED_FIFO priority 1..99 of the control loop's threads (the whole control
    process with control_process); None: normal scheduling.
    fd: open the bus as CAN FD and send FD frames (MIT protocol only). data_bitrate: the FD data phase's
    rate [bit/s] (fd only; at least `bitrate`). bitrate_switch: FD frames switch to the data bitrate (fd only;
    None: True with fd).
    control_rate_hz [Hz], feedback_timeout_s [s] (None: the backend's default; for cia402 also the heartbeat
    consumer time). motion: "smooth" (ruckig,
    real time) or "direct" (the simulation's kinematic fast path for training). Raises ArmSpecError.
    """

    backend: str = "sim"
    mock: bool = False
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    codec: str | None = None
    protocol: str = "mit"
    joint_map: str | Path | None = None
    link_scale: float = 1.0
    camera_shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_turn_deg: tuple[float, float] = (0.0, 0.0)
    camera: str | None = None
    control_rate_hz: float = 250.0
    feedback_timeout_s: float | None = None
    motion: str = "smooth"
    fd: bool = False
    data_bitrate: int | None = None
    bitrate_switch: bool | None = None
    control_process: bool = False
    realtime_priority: int | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ArmSpecError(f"unknown backend {self.backend!r}; choose one of: {', '.join(BACKENDS)}")
        if self.mock and self.backend != "can":
            raise ArmSpecError(f"mock simulates the motors of a CAN arm (backend 'can'); backend {self.backend!r} "
                               "does not use it: drop mock, or use backend 'can'")
        if self.interface is not None:
            _check_interface(self.interface)
        if self.protocol not in PROTOCOLS:
            raise ArmSpecError(f"unknown CAN protocol {self.protocol!r}; choose one of: {', '.join(PROTOCOLS)} "
                               "(mit: MIT actuator frames, cia402: CiA 402 servo drives over CANopen)")
        if self.protocol != "mit" and self.backend != "can":
            raise ArmSpecError(f"protocol {self.protocol!r} is how a CAN arm talks to its drives; backend "
                               f"{self.backend!r} does not use it: drop protocol, or use backend 'can'")
        if self.codec is not None and self.protocol != "mit":
            raise ArmSpecError(f"codec {self.codec!r} is an MIT frame layout; a {self.protocol} arm takes its units "
                               "from the drives' EDS: drop codec")
        if self.codec is not None:
            _check_codec(self.codec)
        if not (np.isfinite(self.link_scale) and self.link_scale > 0):
            raise ArmSpecError(f"link_scale must be a positive number, got {self.link_scale}")
        if self.is_real and self.link_scale != 1.0:
            raise ArmSpecError("link_scale sets the links of a simulated arm (backend 'sim', or a mock CAN arm); a "
                               "real arm has its own: drop it (calibrate them with `reach-stack calibrate kinematics`)")
        self._check_camera_offset()
        if not (np.isfinite(self.control_rate_hz) and self.control_rate_hz > 0):
            raise ArmSpecError(f"control_rate_hz must be positive, got {self.control_rate_hz}")
        if self.motion not in MOTION_MODES:
            raise ArmSpecError(f"unknown motion {self.motion!r}; choose one of: {', '.join(MOTION_MODES)}")
        if self.motion == "direct" and self.backend != "sim":
            raise ArmSpecError("motion 'direct' (teleported poses) exists in simulation only; a CAN arm moves 'smooth'")
        if self.feedback_timeout_s is not None and not self.feedback_timeout_s > 0:
            raise ArmSpecError(f"feedback_timeout_s must be positive, got {self.feedback_timeout_s}")
        check_fd_settings(self.backend, self.protocol, self.fd, self.bitrate, self.data_bitrate, self.bitrate_switch)
        if self.control_process and not self.is_real:
            raise ArmSpecError(
                "control_process runs a real CAN arm's control loop in a process of its own; a mock arm's motors "
                "share this process's bus: run `reach-stack mock-arm --interface udp_multicast` in another "
                "process and deploy to it as to a real arm (docs/can.md), or drop control_process")
        if self.realtime_priority is not None and self.protocol == "cia402" and not self.control_process:
            raise ArmSpecError("a CiA 402 arm takes realtime_priority for its control process: add control_process "
                               "(--control-process), or drop realtime_priority")
        if self.realtime_priority is not None and not (self.backend == "can" and 1 <= self.realtime_priority <= 99):
            raise ArmSpecError(f"realtime_priority is a SCHED_FIFO priority 1..99 for a CAN arm's control loop, got "
                               f"{self.realtime_priority} (backend {self.backend!r})")

    def _check_camera_offset(self) -> None:
        """Raises ArmSpecError for a plant camera offset that is not finite, too large, or set on a real arm."""
        for name, values, size, most in (("camera_shift_m", self.camera_shift_m, 3, MAX_CAMERA_SHIFT_M),
                                         ("camera_turn_deg", self.camera_turn_deg, 2, MAX_CAMERA_TURN_DEG)):
            try:
                numbers = tuple(float(v) for v in values)
            except (TypeError, ValueError):
                raise ArmSpecError(f"{name} must be {size} numbers, got {values!r}") from None
            if len(numbers) != size or not all(np.isfinite(numbers)) or max(map(abs, numbers)) > most:
                raise ArmSpecError(f"{name} must be {size} finite numbers within +-{most:g}, got {values!r}")
            object.__setattr__(self, name, numbers)
        if self.is_real and self.has_camera_offset:
            raise ArmSpecError("camera_shift_m / camera_turn_deg move a simulated plant's camera (backend 'sim', or "
                               "a mock CAN arm); a real arm's camera is where it is: drop them")

    @property
    def has_camera_offset(self) -> bool:
        """Whether the simulated plant's camera is moved from the model's setup."""
        return any(self.camera_shift_m) or any(self.camera_turn_deg)

    @property
    def is_real(self) -> bool:
        """A real arm: CAN without mock (no simulator behind it)."""
        return self.backend == "can" and not self.mock


@dataclass
class OpenedArm:
    """A connected arm and the simulated world it moves in (None on a real arm).

    plant_pose: for a plant that the arm does not move itself (the mock CAN motors run their own
    loop), the motors' joint positions [rad] to pose it with before it is read; None when the plant
    is the arm's own scene. teleport: put the joints at a pose [rad] at once (episode resets), where the
    backend can (the pybullet simulation); None where the arm must move there. can_config / read_can_stats:
    a CAN arm's resolved bus settings and a reader of its counters now (None for the simulation). `arm` is
    a ProcessArm where the spec asked for the control loop in a process of its own.
    """

    arm: ArmFront
    plant: SimScene | None = None
    plant_pose: Callable[[], np.ndarray] | None = None
    teleport: Callable[[np.ndarray], None] | None = None
    can_config: CanArmConfig | Cia402ArmConfig | None = None
    read_can_stats: Callable[[], Counters | None] | None = None

    def close(self) -> None:
        """Close the arm (and a plant made for it)."""
        self.arm.close()


def open_arm(description: RobotDescription, spec: ArmSpec) -> OpenedArm:
    """Open and connect the arm `spec` names for the robot `description` (the nominal model); it is
    INACTIVE until `enable()`.

    Raises ArmSpecError for what the spec misses, HalError when the arm does not come up (closed again).
    """
    if spec.backend == "sim":
        return _open_sim(description, spec)
    if spec.protocol == "cia402":
        return _open_mock_cia402(description, spec) if spec.mock else _open_real_cia402(description, spec)
    if spec.mock:
        return _open_mock_can(description, spec)
    return _open_real_can(description, spec)


def _arm_config(spec: ArmSpec) -> ArmConfig:
    return ArmConfig(control_rate_hz=spec.control_rate_hz, motion=spec.motion)


def plant_description(model: RobotDescription, link_scale: float,
                      camera_shift_m: Sequence[float] = (0.0, 0.0, 0.0),
                      camera_turn_deg: Sequence[float] = (0.0, 0.0)) -> RobotDescription:
    """The arm a simulated plant of `model` is: its links x `link_scale`, seen by the camera `model` has (its own,
    or the one framed from its reach), given explicitly: a real camera stays where it is when the arm differs
    from its model. (Training scenes frame a scaled arm from its own reach instead: reach_stack.train.) That
    camera moved by `camera_shift_m` [m] along the world axes and turned by (yaw, pitch) `camera_turn_deg`
    [deg] (`hal.sim.scene.turned_camera`). Raises RobotConfigError for a URDF robot with link_scale != 1."""
    offset = any(camera_shift_m) or any(camera_turn_deg)
    if link_scale == 1.0 and not offset:
        return model
    eye_m, look_at_m = default_camera_pose(model)
    if offset:
        yaw, pitch = np.radians(np.asarray(camera_turn_deg, dtype=float))
        moved = turned_camera(CameraConfig(eye_m=eye_m, look_at_m=look_at_m), camera_shift_m, (yaw, pitch, 0.0))
        eye_m, look_at_m = moved.eye_m, moved.look_at_m
    arm = model if link_scale == 1.0 else scaled(model, link_scale)
    return replace(arm, camera=CameraPose(eye_m, look_at_m))


def spec_plant(model: RobotDescription, spec: ArmSpec) -> RobotDescription:
    """The plant of a simulated or mock arm opened by `spec` (`plant_description`)."""
    return plant_description(model, spec.link_scale, spec.camera_shift_m, spec.camera_turn_deg)


def _open_sim(model: RobotDescription, spec: ArmSpec) -> OpenedArm:
    from hal.sim.arm import SimArm

    arm = SimArm(spec_plant(model, spec), _arm_config(spec))
    _connect(arm)
    return OpenedArm(arm, plant=arm.scene, teleport=arm.teleport)


def _open_with_plant(model: RobotDescription, spec: ArmSpec,
                     make_arm: Callable[[SimScene], MockCanArm | MockCia402CanArm]) -> OpenedArm:
    """Connect `make_arm(plant)`, an arm that owns a new plant of `model`; the plant is closed if that raises."""
    plant = SimScene(spec_plant(model, spec))
    try:
        arm = make_arm(plant)
        _connect(arm)
    except BaseException:
        plant.close()
        raise
    return OpenedArm(arm, plant=plant, plant_pose=arm.mock.joint_positions, can_config=arm.can_config,
                     read_can_stats=lambda: arm.stats)


def _open_mock_can(model: RobotDescription, spec: ArmSpec) -> OpenedArm:
    from hal.can.mock import MockCanArm

    can_config = CanArmConfig(interface=spec.interface or "virtual", channel=spec.channel, bitrate=spec.bitrate,
                              codec=spec.codec, joint_map=spec.joint_map,
                              feedback_timeout_s=spec.feedback_timeout_s or MOCK_FEEDBACK_TIMEOUT_S, **_fd_args(spec))
    return _open_with_plant(model, spec, lambda plant: MockCanArm(model, _arm_config(spec), can_config, plant=plant,
                                                                  owns_plant=True))


def _open_mock_cia402(model: RobotDescription, spec: ArmSpec) -> OpenedArm:
    from hal.can.cia402.mock import MOCK_SDO_TIMEOUT_S, MockCia402CanArm

    timeout = spec.feedback_timeout_s or MOCK_FEEDBACK_TIMEOUT_S
    config = Cia402ArmConfig(interface=spec.interface or "virtual", channel=spec.channel, bitrate=spec.bitrate,
                             joint_map=spec.joint_map, feedback_timeout_s=timeout, heartbeat_timeout_s=timeout,
                             sdo_timeout_s=MOCK_SDO_TIMEOUT_S)
    return _open_with_plant(model, spec, lambda plant: MockCia402CanArm(model, _arm_config(spec), config, plant=plant,
                                                                        owns_plant=True))


def _open_real_cia402(model: RobotDescription, spec: ArmSpec) -> OpenedArm:
    from hal.can.cia402.arm import Cia402Arm

    camera = _real_arm_camera(spec)
    # a given feedback timeout is the heartbeat consumer's time too, as on the mock drives (a stand-in arm in
    # another process is watched as loosely as the in-process mock)
    timeout = ({"feedback_timeout_s": spec.feedback_timeout_s, "heartbeat_timeout_s": spec.feedback_timeout_s}
               if spec.feedback_timeout_s else {})
    config = Cia402ArmConfig(interface=spec.interface, channel=spec.channel, bitrate=spec.bitrate,
                             joint_map=spec.joint_map, **timeout)
    if spec.control_process:
        return _open_in_process(model, spec, functools.partial(Cia402Arm, model, _arm_config(spec), config), camera,
                                config)
    arm = Cia402Arm(model, _arm_config(spec), config, camera=camera)
    _connect(arm)
    return OpenedArm(arm, can_config=arm.can_config, read_can_stats=lambda: arm.stats)


def _real_arm_camera(spec: ArmSpec):
    """The OpenCV camera of a real CAN arm; raises ArmSpecError when the spec lacks the joint map or camera."""
    from hal.camera import OpenCVCamera

    if spec.joint_map is None:
        ids = "node ids" if spec.protocol == "cia402" else "motor ids"
        raise ArmSpecError(f"a real CAN arm needs its calibration file: pass --joint-map FILE ({ids}, directions, "
                           "gear ratios, zero offsets); see `reach-stack mock-arm --help` and docs/can.md")
    if spec.camera is None:
        raise ArmSpecError("a real CAN arm needs a camera: pass --camera INDEX|FILE|URL (OpenCV)")
    source: int | str = int(spec.camera) if spec.camera.isdigit() else spec.camera
    return OpenCVCamera(source, timeout_s=1.0, max_age_s=0.5)


def _open_real_can(model: RobotDescription, spec: ArmSpec) -> OpenedArm:
    from hal.can.arm import CanArm

    camera = _real_arm_camera(spec)
    timeout = {"feedback_timeout_s": spec.feedback_timeout_s} if spec.feedback_timeout_s else {}
    threads_rt = None if spec.control_process else spec.realtime_priority  # else the whole control process
    can_config = CanArmConfig(interface=spec.interface, channel=spec.channel, bitrate=spec.bitrate, codec=spec.codec,
                              joint_map=spec.joint_map, realtime_priority=threads_rt, **timeout, **_fd_args(spec))
    if spec.control_process:
        return _open_in_process(model, spec, functools.partial(CanArm, model, _arm_config(spec), can_config), camera,
                                can_config)
    arm = CanArm(model, _arm_config(spec), can_config, camera=camera)
    _connect(arm)
    return OpenedArm(arm, can_config=arm.can_config, read_can_stats=lambda: arm.stats)


def _open_in_process(model: RobotDescription, spec: ArmSpec, build: Callable[[], Arm], camera: Camera,
                     config: CanArmConfig | Cia402ArmConfig) -> OpenedArm:
    """A ProcessArm running `build()`'s arm in a control process of its own, connected (the camera here)."""
    arm = ProcessArm(model, _arm_config(spec), build, camera=camera, realtime_priority=spec.realtime_priority)
    arm.connect()
    return OpenedArm(arm, can_config=config, read_can_stats=lambda: arm.stats)


def _fd_args(spec: ArmSpec) -> dict[str, object]:
    return {"fd": spec.fd, "data_bitrate": spec.data_bitrate, "bitrate_switch": spec.bitrate_switch}


def check_fd_settings(backend: str, protocol: str, fd: bool, bitrate: int | None, data_bitrate: int | None,
                      bitrate_switch: bool | None) -> None:
    """Raise ArmSpecError unless the CAN FD settings fit together: FD on a CAN arm of MIT motors, data_bitrate
    and bitrate_switch only with fd, data_bitrate [bit/s] a positive integer not below bitrate [bit/s]."""
    from hal.can.errors import CanConfigError

    flags = "(command line: --fd, --data-bitrate, --bitrate)"
    if fd is True and backend != "can":
        raise ArmSpecError(f"fd (CAN FD) sets the bus of a CAN arm; backend {backend!r} has none: drop fd "
                           "(--fd), or use backend 'can'")
    if fd is True and protocol != "mit":
        raise ArmSpecError(f"fd (CAN FD) is supported for MIT motors only; a {protocol} arm talks classic CANopen "
                           "(the canopen library has no CANopen FD): drop fd (--fd)")
    try:
        validate_fd(CanArmConfig(bitrate=bitrate, fd=fd, data_bitrate=data_bitrate, bitrate_switch=bitrate_switch))
    except CanConfigError as exc:
        raise ArmSpecError(f"{exc} {flags}") from None


def _connect(arm: Arm) -> None:
    """Connect `arm`; closed again when that fails (nothing left running)."""
    try:
        arm.connect()
    except BaseException:
        arm.close()
        raise


def _check_interface(interface: str) -> None:
    import can

    if interface not in can.interfaces.VALID_INTERFACES:
        raise ArmSpecError(f"unknown python-can interface {interface!r}; choose one of: "
                           f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}")


def _check_codec(codec: str) -> None:
    from hal.can.codec import list_codecs

    if codec not in list_codecs():
        raise ArmSpecError(f"unknown CAN codec {codec!r}; choose one of: {', '.join(list_codecs())}")
