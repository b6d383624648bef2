"""Simulated CAN motors, as library code: they answer on a python-can bus like real drives.

- `MockMotor`: one drive's state (enabled, position, velocity, torque, temperature, error) and
  first-order tracking of the commanded position under the velocity limit, stepped by `step(dt_s)`
  so it is deterministic. A drive has a control mode (`control_mode`, default "mit"): in another
  mode it still answers every frame with feedback but misreads MIT commands as its own mode's
  (position modes read bytes 0..3 as a float32 position; velocity mode ignores them). Damiao-layout
  drives answer register reads on 0x7FF (hal.can.damiao: mode, versions, PMAX/VMAX/TMAX, ids).
- `MockMotorBus`: a thread on a python-can bus that decodes frames addressed to its motors,
  advances them on a clock, answers with feedback frames, and injects faults on demand
  (silence, delay, corrupt frames, over-temperature, bus-off). Answers go out as CAN FD frames
  when the request was one.
- `MockArm`: one motor per joint of a RobotDescription behind an optional plant
  (`set_joint_positions(q_rad)`, `render() -> HxWx3 uint8`) that renders a camera from the
  motors' actual positions.

The `virtual` interface of python-can needs no hardware: use it in tests and for trying things out.
"""

from __future__ import annotations

import heapq
import itertools
import math
import struct
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import can
import numpy as np

from hal.arm import ArmConfig
from hal.camera import SimCamera
from hal.can.arm import CanArm, CanArmConfig
from hal.can.bus import open_bus
from hal.can.codec import Codec, Feedback, MotorCommand, Special, get_codec
from hal.can.damiao import MODE_CODES, REGISTER_ID, Register, encode_reply, parse_request
from hal.can.errors import CanError, FrameError
from hal.can.joint_map import JointMap
from hal.can.mit import OVER_TEMPERATURE_CODE
from hal.can.mock_base import MockOwner, Plant, PlantMock
from hal.can.motor_models import MotorModel
from robots.description import RobotDescription

Clock = Callable[[], float]


@dataclass(frozen=True)
class MockMotorConfig:
    """Behaviour of a simulated drive.

    tracking_time_constant_s: first-order time constant of position tracking [s];
    velocity_limit_rad_s: cap on |velocity| (None: the model's frame range);
    ambient_temperature_c / over_temperature_c: reported temperatures, healthy and after injection [°C].
    firmware_version / hardware_version: what a Damiao-layout drive reports in SW_VER / HW_VER.
    """

    tracking_time_constant_s: float = 0.02
    velocity_limit_rad_s: float | None = None
    ambient_temperature_c: float = 30.0
    over_temperature_c: float = 110.0
    firmware_version: int = 5013
    hardware_version: int = 3


class MockMotor:
    """One simulated MIT-mode drive (motor side units: rad, rad/s, N·m)."""

    def __init__(
        self,
        motor_id: int,
        model: MotorModel,
        feedback_id: int,
        codec: str = "mit",
        position_rad: float = 0.0,
        config: MockMotorConfig | None = None,
        control_mode: str = "mit",
    ) -> None:
        _check_mode(control_mode)
        self.control_mode = control_mode
        self.motor_id = motor_id
        self.feedback_id = feedback_id
        self.model = model
        self.codec: Codec = get_codec(codec, model)
        self.config = config or MockMotorConfig()
        limit = model.speed_limit_rad_s
        if self.config.velocity_limit_rad_s is not None:
            limit = min(limit, self.config.velocity_limit_rad_s)
        self.velocity_limit_rad_s = limit
        self.enabled = False
        self.position_rad = float(position_rad)
        self.velocity_rad_s = 0.0
        self.torque_nm = 0.0
        self.temperature_c = self.config.ambient_temperature_c
        self.error_code: int | None = None
        self.command: MotorCommand | None = None
        self.commands_received = 0

    @property
    def fault(self) -> bool:
        """True after an injected drive error (the drive is then disabled until `clear_error`)."""
        return self.error_code is not None

    def step(self, dt_s: float) -> None:
        """Advance `dt_s` seconds: track the commanded position (first order, velocity-limited)."""
        if dt_s <= 0:
            return
        cmd = self.command
        if not self.enabled or cmd is None or cmd.kp <= 0:
            self.velocity_rad_s = 0.0
            self.torque_nm = 0.0
            return
        alpha = 1.0 - math.exp(-dt_s / self.config.tracking_time_constant_s)
        max_step = self.velocity_limit_rad_s * dt_s
        delta = min(max((cmd.position_rad - self.position_rad) * alpha, -max_step), max_step)
        self.position_rad += delta
        self.velocity_rad_s = delta / dt_s
        torque = cmd.kp * (cmd.position_rad - self.position_rad) + cmd.kd * (
            cmd.velocity_rad_s - self.velocity_rad_s
        )
        self.torque_nm = min(max(torque + cmd.torque_nm, self.model.t_min_nm), self.model.t_max_nm)

    def handle(self, data: bytes) -> None:
        """Apply one received payload (special frame or motion command). Raises FrameError if invalid."""
        kind = self.codec.classify(data)
        if kind is None:
            command = self.codec.decode_command(data)
            self.commands_received += 1
            if self.enabled:
                self.command = command if self.control_mode == "mit" else self._misread(data)
        else:
            _SPECIAL_ACTIONS[kind](self)

    def _misread(self, data: bytes) -> MotorCommand | None:
        """An MIT payload as a drive in another mode reads it: position modes take bytes 0..3 as float32."""
        if self.control_mode not in ("pos_vel", "pos_force"):
            return None
        (position,) = struct.unpack("<f", bytes(data[:4]))
        if not math.isfinite(position):
            return None
        position = min(max(position, self.model.p_min_rad), self.model.p_max_rad)
        return MotorCommand(position, 0.0, kp=1.0)

    def register_value(self, register: int) -> int | float | None:
        """What a Damiao drive answers to a read of `register` (RID); None for registers it does not serve."""
        m, cfg = self.model, self.config
        values = {
            Register.MST_ID: self.feedback_id, Register.ESC_ID: self.motor_id,
            Register.CTRL_MODE: MODE_CODES[self.control_mode],
            Register.HW_VER: cfg.hardware_version, Register.SW_VER: cfg.firmware_version,
            Register.PMAX: m.p_max_rad, Register.VMAX: m.v_max_rad_s, Register.TMAX: m.t_max_nm,
        }
        return values.get(register)

    def _enable(self) -> None:
        if self.error_code is None:
            self.enabled = True
            self.command = None

    def _disable(self) -> None:
        self.enabled = False
        self.command = None

    def _set_zero(self) -> None:
        self.position_rad = 0.0

    def inject_over_temperature(self) -> None:
        """Raise the temperature past the limit: the drive reports an error and disables itself."""
        self.temperature_c = self.config.over_temperature_c
        self.error_code = OVER_TEMPERATURE_CODE.get(self.model.feedback_layout, -1)
        self._disable()

    def clear_error(self) -> None:
        """Back to healthy (ambient temperature, no error); enable again to move."""
        self.temperature_c = self.config.ambient_temperature_c
        self.error_code = None

    def feedback(self) -> Feedback:
        """The drive's current feedback (motor side)."""
        code = self.error_code if self.error_code is not None and self.error_code >= 0 else None
        return Feedback(
            motor_id=self.motor_id,
            position_rad=self.position_rad,
            velocity_rad_s=self.velocity_rad_s,
            torque_nm=self.torque_nm,
            temperature_c=self.temperature_c,
            rotor_temperature_c=self.temperature_c,
            error_code=code,
            enabled=self.enabled,
        )

    def feedback_payload(self) -> bytes:
        """Encoded feedback frame payload."""
        return self.codec.encode_feedback(self.feedback())


def _check_mode(mode: str) -> None:
    if mode not in MODE_CODES:
        raise CanError(f"unknown control mode {mode!r}; a mock drive runs in one of {sorted(MODE_CODES)}")


_SPECIAL_ACTIONS: dict[Special, Callable[[MockMotor], None]] = {
    Special.ENABLE: MockMotor._enable,
    Special.DISABLE: MockMotor._disable,
    Special.SET_ZERO: MockMotor._set_zero,
}


@dataclass
class MotorFaults:
    """Faults injected into one motor's answers."""

    silent: bool = False
    delay_s: float = 0.0
    corrupt: bool = False


@dataclass
class MockBusStats:
    """Counters of a MockMotorBus."""

    frames_received: int = 0
    frames_sent: int = 0
    invalid_frames: int = 0
    send_errors: int = 0


@dataclass(order=True)
class _Scheduled:
    due_s: float
    seq: int
    message: can.Message = field(compare=False)


class MockMotorBus:
    """A thread answering on `bus` for `motors`, like drives on a real bus.

    `bus` may be None until `start()` (set the attribute first). Every valid frame addressed to a
    motor advances the motors to the clock's time, is applied,
    and gets one feedback frame back (on the motor's feedback id), unless a fault says otherwise.
    Call `start()` / `stop()` (or use it as a context manager). Thread-safe fault setters.
    """

    def __init__(
        self,
        bus: can.BusABC | None,
        motors: Sequence[MockMotor],
        clock: Clock = time.monotonic,
        seed: int = 0,
        poll_s: float = 0.01,
    ) -> None:
        self.bus = bus
        self.motors = {m.motor_id: m for m in motors}
        self.clock = clock
        self.poll_s = poll_s
        self.stats = MockBusStats()
        self.faults = {m.motor_id: MotorFaults() for m in motors}
        self._bus_off = False
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending: list[_Scheduled] = []
        self._seq = itertools.count()
        self._last_step_s = clock()

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> MockMotorBus:
        """Start the answering thread (idempotent). Raises CanError without a bus."""
        if self.bus is None:
            raise CanError("MockMotorBus has no bus to answer on; pass one (MockArm.start() opens its own)")
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._last_step_s = self.clock()
            self._thread = threading.Thread(target=self._run, name="mock-motor-bus", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (the bus stays open; its owner shuts it down)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    @property
    def thread_id(self) -> int | None:
        """Native id of the answering thread (None while stopped), e.g. for os.sched_setscheduler."""
        thread = self._thread
        return thread.native_id if thread is not None and thread.is_alive() else None

    def __enter__(self) -> MockMotorBus:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- fault injection -----------------------------------------------------------------------
    def _fault(self, motor_id: int) -> MotorFaults:
        if motor_id not in self.faults:
            raise KeyError(f"no mock motor with id {motor_id}; motors: {sorted(self.faults)}")
        return self.faults[motor_id]

    def set_silent(self, motor_id: int, silent: bool = True) -> None:
        """The motor stops (or resumes) answering; it still follows commands."""
        with self._lock:
            self._fault(motor_id).silent = silent

    def set_delay(self, motor_id: int, delay_s: float) -> None:
        """Each answer of the motor leaves `delay_s` seconds after its command."""
        with self._lock:
            self._fault(motor_id).delay_s = float(delay_s)

    def set_corrupt(self, motor_id: int, corrupt: bool = True) -> None:
        """The motor's answers become truncated frames with random content (seeded)."""
        with self._lock:
            self._fault(motor_id).corrupt = corrupt

    def inject_over_temperature(self, motor_id: int) -> None:
        """The motor overheats: reports the family's over-temperature error and disables itself."""
        with self._lock:
            self._fault(motor_id)
            self.motors[motor_id].inject_over_temperature()

    def set_control_mode(self, motor_id: int, mode: str) -> None:
        """The drive is (re)configured to `mode` ("mit", "pos_vel", "vel", "pos_force"); it drops its command."""
        _check_mode(mode)
        with self._lock:
            self._fault(motor_id)
            motor = self.motors[motor_id]
            motor.control_mode = mode
            motor.command = None

    def set_bus_off(self, off: bool = True) -> None:
        """Bus-off: no motor receives or answers anything until cleared."""
        with self._lock:
            self._bus_off = off

    def clear_faults(self) -> None:
        """Remove every injected fault (motors with an error must be enabled again)."""
        with self._lock:
            self._bus_off = False
            for motor_id, motor in self.motors.items():
                self.faults[motor_id] = MotorFaults()
                motor.clear_error()

    # --- simulation ------------------------------------------------------------------------------
    def advance(self) -> None:
        """Step every motor to the clock's current time."""
        with self._lock:
            now = self.clock()
            dt = now - self._last_step_s
            self._last_step_s = now
            for motor in self.motors.values():
                motor.step(dt)

    def joint_order_positions(self, ids: Sequence[int]) -> np.ndarray:
        """Motor positions [rad] for `ids` (advanced to now)."""
        self.advance()
        with self._lock:
            return np.array([self.motors[i].position_rad for i in ids], dtype=np.float64)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._flush_due()
            try:
                msg = self.bus.recv(timeout=self._recv_timeout())
            except can.CanError:
                if self._stop.is_set():
                    return
                continue
            if msg is not None:
                self._on_message(msg)

    def _recv_timeout(self) -> float:
        with self._lock:
            if not self._pending:
                return self.poll_s
            return min(self.poll_s, max(0.0, self._pending[0].due_s - self.clock()))

    def _on_message(self, msg: can.Message) -> None:
        with self._lock:
            if self._bus_off or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                return
            motor = self.motors.get(msg.arbitration_id)
            if motor is None:
                if msg.arbitration_id == REGISTER_ID:
                    self._on_register_request(msg)
                return
            self.stats.frames_received += 1
            self.advance()
            try:
                motor.handle(bytes(msg.data))
            except FrameError:
                self.stats.invalid_frames += 1
                return
            faults = self.faults[motor.motor_id]
            if faults.silent:
                return
            payload = self._corrupted(motor) if faults.corrupt else motor.feedback_payload()
            self._answer(motor, payload, msg)
        self._flush_due()

    def _on_register_request(self, msg: can.Message) -> None:
        """A Damiao register read: the addressed Damiao-layout drive answers on its feedback id (lock held)."""
        request = parse_request(bytes(msg.data))
        motor = self.motors.get(request[0]) if request is not None else None
        if motor is None or motor.model.feedback_layout != "damiao" or self.faults[motor.motor_id].silent:
            return
        self.stats.frames_received += 1
        value = motor.register_value(request[1])
        if value is not None:
            self._answer(motor, encode_reply(motor.motor_id, request[1], value), msg)

    def _answer(self, motor: MockMotor, payload: bytes, request: can.Message) -> None:
        """Queue `payload` on the motor's feedback id after its delay, FD when the request was (lock held)."""
        reply = can.Message(arbitration_id=motor.feedback_id, data=payload, is_extended_id=False,
                            is_fd=request.is_fd, bitrate_switch=request.is_fd and request.bitrate_switch)
        delay = self.faults[motor.motor_id].delay_s
        heapq.heappush(self._pending, _Scheduled(self.clock() + delay, next(self._seq), reply))

    def _corrupted(self, motor: MockMotor) -> bytes:
        good = motor.feedback_payload()
        shortest = min(motor.codec.layout.lengths) if hasattr(motor.codec, "layout") else len(good)
        length = int(self._rng.integers(0, shortest))
        return bytes(self._rng.integers(0, 256, size=length, dtype=np.uint8).tolist())

    def _flush_due(self) -> None:
        while True:
            with self._lock:
                if not self._pending or self._pending[0].due_s > self.clock() or self._bus_off:
                    if self._bus_off:
                        self._pending.clear()
                    return
                item = heapq.heappop(self._pending)
            try:
                self.bus.send(item.message)
                self.stats.frames_sent += 1
            except can.CanError:
                self.stats.send_errors += 1


def unique_channel(prefix: str = "reach-stack-mock") -> str:
    """A virtual-bus channel name no other bus uses (isolates tests and mock arms)."""
    return f"{prefix}-{uuid.uuid4().hex[:12]}"


class MockArm(PlantMock):
    """One simulated motor per joint of `description`, answering on a CAN bus.

    Motors start at the home pose. `channel` is where a CanArm connects (same `interface`).
    With a `plant`, `camera` renders the motors' actual joint positions (hal.camera.SimCamera).
    `bus` gives direct access to fault injection (MockMotorBus). `control_modes`: {motor id: mode}
    of drives configured in another mode than "mit". `fd`: open the bus as a CAN FD bus (`data_bitrate`:
    its data-phase rate [bit/s], where the interface takes one).
    """

    camera_name = "can-mock"

    def __init__(
        self,
        description: RobotDescription,
        joint_map: JointMap | None = None,
        plant: Plant | None = None,
        interface: str = "virtual",
        channel: str | None = None,
        clock: Clock = time.monotonic,
        motor_config: MockMotorConfig | None = None,
        seed: int = 0,
        control_modes: Mapping[int, str] | None = None,
        fd: bool = False,
        data_bitrate: int | None = None,
    ) -> None:
        self.description = description
        self.fd = fd
        self.data_bitrate = data_bitrate
        self.joint_map = joint_map or JointMap.default_for(description)
        self.joint_map.check_fits(description)
        self.interface = interface
        self.channel = channel if channel is not None else unique_channel()
        self.plant = plant
        self._plant_lock = threading.Lock()
        home_motor, _ = self.joint_map.to_motor(description.home, np.zeros(description.n_joints))
        modes = dict(control_modes or {})
        unknown = sorted(set(modes) - set(self.joint_map.motor_ids))
        if unknown:
            raise CanError(f"control_modes names motor id(s) {unknown} that are not in the joint map "
                           f"(ids {list(self.joint_map.motor_ids)})")
        self.motors = [
            MockMotor(j.motor_id, j.motor_model, j.feedback_id, self.joint_map.codec, float(p), motor_config,
                      control_mode=modes.get(j.motor_id, "mit"))
            for j, p in zip(self.joint_map.joints, home_motor, strict=True)
        ]
        self._can_bus: can.BusABC | None = None  # opened by start(): an unstarted mock holds no bus
        self.bus = MockMotorBus(None, self.motors, clock=clock, seed=seed)
        self._camera: SimCamera | None = None

    def start(self) -> MockArm:
        """Start answering on the bus (reopens it after close(); the motors keep their state)."""
        if self._can_bus is None:
            self._can_bus = open_bus(interface=self.interface, channel=self.channel, fd=self.fd,
                                     data_bitrate=self.data_bitrate)
            self.bus.bus = self._can_bus
        self.bus.start()
        return self

    def close(self) -> None:
        """Stop the motors' thread and release the bus (idempotent)."""
        self.bus.stop()
        if self._can_bus is not None:
            self._can_bus.shutdown()
            self._can_bus = None
            self.bus.bus = None

    def joint_positions(self) -> np.ndarray:
        """Actual joint positions [rad] of the motors, through the joint map."""
        motor = self.bus.joint_order_positions(self.joint_map.motor_ids)
        q, _ = self.joint_map.to_joint(motor, np.zeros_like(motor))
        return q


class MockCanArm(MockOwner, CanArm):
    """A CanArm with its own MockArm on a private virtual-bus channel: the whole CAN stack, no hardware.

    `connect()` starts the simulated motors, then connects; `close()` closes both. The camera is the
    mock arm's (renders `plant`, if given). `mock` gives access to fault injection.
    """

    def __init__(self, description: RobotDescription, config: ArmConfig | None = None,
                 can_config: CanArmConfig | None = None, plant: Plant | None = None,
                 motor_config: MockMotorConfig | None = None, seed: int = 0, owns_plant: bool = False) -> None:
        cfg = can_config or CanArmConfig()
        jmap = cfg.joint_map if isinstance(cfg.joint_map, JointMap) else (
            JointMap.load(cfg.joint_map) if cfg.joint_map is not None else JointMap.default_for(description))
        interface = cfg.interface or "virtual"
        self.mock = MockArm(description, jmap, plant, interface=interface, channel=cfg.channel,
                            motor_config=motor_config, seed=seed, fd=cfg.fd)
        cfg = replace(cfg, interface=interface, channel=self.mock.channel, joint_map=jmap)
        self._owns_plant = owns_plant
        super().__init__(description, config, cfg, camera=self.mock.camera)


class FrameFuzzer:
    """Seeded random and corrupted CAN frames, for robustness tests and the fuzz benchmark.

    A mix of: random standard/extended ids with random payloads; random payloads on the map's
    feedback ids; genuine feedback frames with flipped bits, truncated or extended; remote and
    error frames. Frames that a drive of `joint_map` could genuinely have sent (right id, length
    and motor id, a valid code) are left out: CAN's CRC makes those indistinguishable from real
    feedback, so no receiver may reject them. `skipped` counts how many were left out.
    """

    def __init__(self, joint_map: JointMap, seed: int = 0) -> None:
        self.joint_map = joint_map
        self.rng = np.random.default_rng(seed)
        self.skipped = 0
        self._codecs = [get_codec(joint_map.codec, j.motor_model) for j in joint_map.joints]
        self._feedback_ids = [j.feedback_id for j in joint_map.joints]

    def is_genuine(self, msg: can.Message) -> bool:
        """True when `msg` decodes as valid feedback of one of the map's motors."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        for jm, codec in zip(self.joint_map.joints, self._codecs, strict=True):
            if jm.feedback_id != msg.arbitration_id:
                continue
            try:
                if codec.decode_feedback(bytes(msg.data)).motor_id == codec.feedback_motor_id(jm.motor_id):
                    return True
            except FrameError:
                continue
        return False

    def frames(self, n: int) -> list[can.Message]:
        """`n` frames, none of them genuine feedback."""
        out: list[can.Message] = []
        while len(out) < n:
            msg = self._one()
            if self.is_genuine(msg):
                self.skipped += 1
            else:
                out.append(msg)
        return out

    def _template(self) -> tuple[int, bytes]:
        joint = int(self.rng.integers(0, self.joint_map.n_joints))
        jm, codec = self.joint_map.joints[joint], self._codecs[joint]
        lo, hi = jm.motor_model.p_min_rad, jm.motor_model.p_max_rad
        fb = Feedback(jm.motor_id, float(self.rng.uniform(lo, hi)), 0.0, 0.0, 30.0, 30.0, enabled=True)
        return jm.feedback_id, codec.encode_feedback(fb)

    def _one(self) -> can.Message:
        rng = self.rng
        kind = int(rng.integers(0, 6))
        data = bytes(rng.integers(0, 256, size=int(rng.integers(0, 9)), dtype=np.uint8).tolist())
        if kind == 0:
            return can.Message(arbitration_id=int(rng.integers(0, 1 << 29)), data=data, is_extended_id=True)
        if kind == 1:
            return can.Message(arbitration_id=int(rng.integers(0, 0x800)), data=data, is_extended_id=False)
        if kind == 2:
            ident = int(rng.choice(self._feedback_ids))
            return can.Message(arbitration_id=ident, data=data, is_extended_id=False)
        ident, good = self._template()
        if kind == 3:  # bit flips
            flipped = bytearray(good)
            for _ in range(int(rng.integers(1, 4))):
                flipped[int(rng.integers(0, len(flipped)))] ^= 1 << int(rng.integers(0, 8))
            return can.Message(arbitration_id=ident, data=bytes(flipped), is_extended_id=False)
        if kind == 4:  # truncated or extended
            grow = len(good) < 8 and rng.random() < 0.5
            body = good + b"\0" if grow else good[: int(rng.integers(0, len(good)))]
            return can.Message(arbitration_id=ident, data=body, is_extended_id=False)
        if rng.random() < 0.5:
            return can.Message(arbitration_id=ident, is_remote_frame=True, dlc=int(rng.integers(0, 9)),
                               is_extended_id=False)
        return can.Message(arbitration_id=0, is_error_frame=True, data=data)
