"""`CanArm`: the CAN-bus backend of `hal.Arm` (python-can; MIT-protocol motors by default).

Only the driver part lives here; checks, clamping and ruckig smoothing are the front's.

Threads (both started by `connect()`, stopped by `close()`):

- receive: `bus.recv(timeout)` in a loop; each frame is routed by (feedback id, motor id in the
  frame) to its joint and decoded. Frames that are not for us, fail to decode, are older than the
  newest accepted one of that motor (reordered), older than `max_feedback_age_s` (stale), or
  jump further than the motor could move (implausible) are dropped and counted in `stats`;
  they never change the joint state and never stop the loop.
- control: absolute `time.perf_counter()` deadlines at `ArmConfig.control_rate_hz`. Each period:
  apply a fault requested by the receive path, run the feedback watchdog (a motor silent for
  `feedback_timeout_s` -> `fault()` -> stop frames in the same period), then `control_step()`
  while ACTIVE or braking after `stop()` (-> `_driver_write` sends one command per motor), or the
  `stop_mode` frames otherwise (MIT drives answer every frame, so feedback keeps flowing while
  stopped). So `stop()` is a controlled stop: ruckig brakes to rest, then "disable" drops the
  drives or "hold" holds the measured pose; a `fault()` (lost feedback, drive error, bus
  failure) sends the stop_mode frames at once.

Sending: each period's frames (one per motor) share `send_timeout_s` of waiting for the bus, one
try each, under the front's lock. Frames that failed are retried by the control thread after the
period, outside that lock, with exponential back-off, all within `send_retry_budget_s`; then the
arm faults. stop() therefore waits at most for one period's frames and then sends its own: on a
failing bus it returns within one control period + one send timeout. Error frames and receive
errors in a row beyond a limit fault the arm.

Another master: a frame on one of our motors' command ids that this arm did not send faults the
arm, naming the id. python-can does not deliver a bus's own frames back to it unless
`receive_own_messages` is set; an echo that does come back has `is_rx` False (virtual, socketcan),
so it is never taken for a foreign frame. Feedback that jumps further than the drive can move,
`_IMPLAUSIBLE_IN_A_ROW` frames in a row from one motor (a re-zeroed encoder, a forger), faults too.

Motion monitor (hal.monitor, run by the front every period): the CAN arm reports each joint's
sample time (the frame's bus timestamp) and declares `tracking_lag_s` as the time its drives may
trail a setpoint; feedback stamped further in the future than `max_feedback_age_s` is dropped.

Threads belong to one connection: each gets that connection's bus and stop event, and connect()
refuses while a thread of an earlier connection is still alive (blocked in a bus call).

Control mode: before enabling, connect() reads each motor's control mode where its family tells
it (hal.can.scan.check_modes: Damiao register reads, read-only) and refuses with MotorModeError
when a motor is in another mode than MIT: such a drive answers MIT frames but misreads them.

CAN FD (`fd=True`): the bus is opened as an FD bus and every frame goes out as an FD frame
(`bitrate_switch` for the data phase); feedback may come back classic or FD. On a classic bus an
FD frame is not taken as feedback (counted as ignored, one WARNING names the id).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from hal.arm import Arm, ArmConfig
from hal.camera import Camera
from hal.can.bus import open_bus
from hal.can.bus_driver import BusDriver
from hal.can.codec import Codec, Feedback, MotorCommand, Special, get_codec
from hal.can.counters import Counters
from hal.can.errors import CanBusError, CanConfigError, CanError, FrameError, MotorNotAnsweringError
from hal.can.joint_map import JointMap
from hal.can.scan import check_modes
from hal.monitor import Tracking
from hal.realtime import request_fifo
from hal.types import ArmState, ArmStatus
from robots.description import RobotDescription

log = logging.getLogger(__name__)

# Position slack of the plausibility check, in quantisation steps of the 16-bit position field.
_PLAUSIBLE_SLACK_STEPS = 4
_POSITION_BITS = 16
# Wake this long after the watchdog deadline so the check sees the feedback as too old [s].
_WATCHDOG_WAKE_SLACK_S = 1e-5
# How long close() waits for each thread before giving up on it (it then blocks reconnecting) [s].
_JOIN_TIMEOUT_S = 2.0
# Implausible feedback frames in a row from one motor that fault the arm (a re-zeroed or forged reading).
_IMPLAUSIBLE_IN_A_ROW = 3


@dataclass(frozen=True)
class CanArmConfig:
    """How a CanArm talks to its motors.

    interface / channel / bitrate: python-can bus; None falls back to python-can's config
        (CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE, ~/.canrc).
    codec: codec name (None: the joint map's). joint_map: a JointMap, a calibration file path, or
        None for `JointMap.default_for(description)` (the mock arm's map).
    feedback_timeout_s: a motor silent this long faults the arm [s].
    connect_timeout_s: every motor must answer the enable frame within this time [s].
    stop_mode: "disable" (drives go limp) or "hold" (hold the measured position with kp/kd).
    kp [N·m/rad] / kd [N·m·s/rad]: MIT gains of position commands (motor side).
    send_timeout_s: how long one period's frames (one per motor) may wait for the bus in total; each
        frame's try gets an equal share [s]. None: half a control period. At most one period.
    send_retries / send_backoff_s: retries of a failed command frame, after the period and outside
        the front's lock, the first wait doubling each time [s]. Stop frames are not retried: they go
        out again every period, one try per motor. Enable/disable frames are retried at once.
    send_retry_budget_s: cap on the time all retries of one period take, waits included [s]. None:
        half a control period; send_timeout_s + send_retry_budget_s must fit in one period.
    tracking_lag_s: how long the drives' measured position may trail a setpoint (bus round trip +
        position tracking) [s]; the motion monitor's following-error check allows for it.
    max_feedback_age_s: feedback older than this when read is stale and dropped [s].
    max_bus_errors: error frames / receive errors in a row that fault the arm.
    recv_poll_s: receive timeout per loop turn (bounds how fast close() stops the thread) [s].
    realtime_priority: SCHED_FIFO priority (1..99) for the control and receive threads, as robot
        control stacks use (Linux; needs CAP_SYS_NICE or an rtprio limit). None: normal scheduling.
        If the OS refuses, a WARNING is logged and the threads run normally; `CanArm.realtime_status`
        says what each thread got.
    freeze_heap: at connect, freeze the heap (`hal.realtime.freeze_heap`): the garbage collector's full
        collections, which stop every thread of the process for 90-190 ms with torch loaded, then scan
        only objects made after the connect. False leaves the collector as it is.
    fd: open the bus as CAN FD and send FD frames. data_bitrate: the data phase's rate [bit/s] (FD
        only; at least `bitrate`). bitrate_switch: FD frames switch to the data bitrate (FD only;
        None: True with fd).
    mode_check: "lenient" refuses a motor that reports another control mode and connects with a
        WARNING when a motor that should tell its mode does not; "strict" refuses that too; "off"
        skips the check. mode_probe_timeout_s: how long the mode read waits for the answers [s].
    """

    interface: str | None = None
    channel: str | int | None = None
    bitrate: int | None = None
    codec: str | None = None
    joint_map: JointMap | str | Path | None = None
    feedback_timeout_s: float = 0.1
    connect_timeout_s: float = 1.0
    stop_mode: str = "disable"
    kp: float = 50.0
    kd: float = 1.0
    send_timeout_s: float | None = None
    send_retries: int = 3
    send_backoff_s: float = 0.0002
    send_retry_budget_s: float | None = None
    tracking_lag_s: float = 0.05
    max_feedback_age_s: float = 0.1
    max_bus_errors: int = 20
    recv_poll_s: float = 0.02
    realtime_priority: int | None = None
    freeze_heap: bool = True
    fd: bool = False
    data_bitrate: int | None = None
    bitrate_switch: bool | None = None
    mode_check: str = "lenient"
    mode_probe_timeout_s: float = 0.1


_MODE_CHECKS = ("lenient", "strict", "off")


@dataclass
class CanArmStats(Counters):
    """Counters of the CAN backend, counted by the receive, send and control threads (read them any time)."""

    frames_received: int = 0  # counted after the frame is handled, so the other counters already show it
    feedback_accepted: int = 0
    ignored_frames: int = 0  # not addressed to us (other ids, remote or extended frames)
    decode_errors: int = 0  # addressed to a feedback id but not a valid frame of one of our motors
    stale: int = 0  # older than max_feedback_age_s, or stamped that far in the future
    reordered: int = 0
    implausible: int = 0
    error_frames: int = 0
    foreign_commands: int = 0  # frames on our motors' command ids that this arm did not send
    own_echoes: int = 0  # our own frames delivered back by the interface
    bus_errors: int = 0
    send_failures: int = 0
    commands_sent: int = 0
    stop_frames_sent: int = 0
    codec_clamps: int = 0
    overruns: int = 0

    @property
    def rejected(self) -> int:
        """Received frames that did not become joint state."""
        return (self.ignored_frames + self.decode_errors + self.stale + self.reordered + self.implausible
                + self.error_frames + self.foreign_commands + self.own_echoes)


@dataclass(frozen=True)
class CodecClamp:
    """A command value the codec had to clamp: the joint, the motor id and the clamped fields."""

    joint: str
    motor_id: int
    fields: tuple[str, ...]


@dataclass
class _Measured:
    """Motor-side measured state, one entry per joint (guarded by CanArm._state_lock)."""

    n: int
    position: np.ndarray = field(init=False)
    velocity: np.ndarray = field(init=False)
    torque: np.ndarray = field(init=False)
    temperature: np.ndarray = field(init=False)
    fresh_s: np.ndarray = field(init=False)  # monotonic time of the last accepted feedback
    bus_ts: np.ndarray = field(init=False)  # bus timestamp of the last accepted feedback
    implausible_run: np.ndarray = field(init=False)  # implausible frames in a row

    def __post_init__(self) -> None:
        self.position = np.zeros(self.n)
        self.velocity = np.zeros(self.n)
        self.torque = np.zeros(self.n)
        self.temperature = np.full(self.n, np.nan)
        self.fresh_s = np.full(self.n, -np.inf)
        self.bus_ts = np.full(self.n, -np.inf)
        self.implausible_run = np.zeros(self.n, dtype=np.int64)


def _resolve_joint_map(source: JointMap | str | Path | None, description: RobotDescription) -> JointMap:
    if source is None:
        return JointMap.default_for(description)
    if isinstance(source, JointMap):
        return source
    return JointMap.load(source)


class CanArm(BusDriver, Arm):
    """An arm whose joints are MIT-protocol motors on a python-can bus (real or the mock arm's)."""

    def __init__(self, description: RobotDescription, config: ArmConfig | None = None,
                 can_config: CanArmConfig | None = None, camera: Camera | None = None) -> None:
        self.can_config = can_config or CanArmConfig()
        _validate_config(self.can_config)
        if config is not None and config.motion != "smooth":
            # "direct" writes a whole goal as one setpoint: on real drives that is a position jump
            raise CanConfigError(f"a CAN arm moves only with motion='smooth' (ruckig), got {config.motion!r}")
        self.joint_map = _resolve_joint_map(self.can_config.joint_map, description)
        self.joint_map.check_fits(description)
        codec_name = self.can_config.codec or self.joint_map.codec
        self._codecs: list[Codec] = [get_codec(codec_name, j.motor_model) for j in self.joint_map.joints]
        _check_gains(self.can_config, self.joint_map)
        self._routes: dict[int, list[tuple[int, int]]] = collections.defaultdict(list)
        for i, (jm, codec) in enumerate(zip(self.joint_map.joints, self._codecs, strict=True)):
            self._routes[jm.feedback_id].append((codec.feedback_motor_id(jm.motor_id), i))
        n = self.joint_map.n_joints
        self._speed_limit = np.array([j.motor_model.speed_limit_rad_s for j in self.joint_map.joints])
        self._position_slack = np.array([
            _PLAUSIBLE_SLACK_STEPS * (j.motor_model.p_max_rad - j.motor_model.p_min_rad) / (2**_POSITION_BITS - 1)
            for j in self.joint_map.joints])
        self.stats = CanArmStats()
        self._hold_motor: np.ndarray | None = None  # motor-side hold pose of the current stop [rad]
        self.last_codec_clamp: CodecClamp | None = None
        self._warned_clamps: set[tuple[str, tuple[str, ...]]] = set()
        self._measured = _Measured(n)
        self._state_lock = threading.Lock()
        self._fault_lock = threading.Lock()
        self._pending_fault: str | None = None
        self._bus: can.BusABC | None = None
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()  # replaced by each connection: its threads keep their own
        self._wake = threading.Event()
        self._command_ids = frozenset(self.joint_map.motor_ids)
        # one bus try at a time; stop() and every new round bump the epoch, which cancels pending retries
        self._send_lock = threading.Lock()
        self._send_epoch = 0
        self._stop_waiting = threading.Event()
        self._retry: tuple[int, list[tuple[int, bytes, str]]] | None = None
        self._enable_grace_until_s = 0.0
        self._bus_error_run = 0
        self.tick_times_s: collections.deque[float] = collections.deque(maxlen=200_000)
        self.realtime_status: dict[str, str] = {}  # thread name -> "SCHED_FIFO <p>" or why it was refused
        self._fd = self.can_config.fd
        self._bitrate_switch = self._fd and self.can_config.bitrate_switch is not False
        self._warned_fd = False
        super().__init__(description, config, camera)
        self._period_s = 1.0 / self.config.control_rate_hz
        self._send_timeout_s, self._retry_budget_s = _send_budgets(self.can_config, self._period_s)
        self._try_timeout_s = self._send_timeout_s / max(1, n)

    # ------------------------------------------------------------------ public extras
    @property
    def bus(self) -> can.BusABC | None:
        """The open python-can bus (None while disconnected)."""
        return self._bus

    def motor_temperatures_c(self) -> np.ndarray:
        """Last reported drive temperatures [°C] per joint (NaN where the family reports none)."""
        with self._state_lock:
            return self._measured.temperature.copy()

    # ------------------------------------------------------------------ driver hooks
    def _driver_connect(self) -> None:
        cfg = self.can_config
        alive = [t.name for t in self._threads if t.is_alive()]
        if alive:
            raise CanBusError(
                f"cannot connect: thread(s) {alive} of the previous connection are still blocked in the bus "
                "driver; a second set would share the state with them. Wait until they return (check the "
                "interface driver), then connect again")
        self._threads = []
        self._bus = open_bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate, fd=cfg.fd,
                             data_bitrate=cfg.data_bitrate)
        if cfg.mode_check != "off":
            try:
                check_modes(self._bus, self.joint_map, cfg.mode_probe_timeout_s, strict=cfg.mode_check == "strict",
                            where=f"{cfg.interface}:{cfg.channel}")
            except BaseException:
                self._bus.shutdown()
                self._bus = None
                raise
        self._measured = _Measured(self.joint_map.n_joints)
        self._pending_fault = None
        self._retry = None
        self._bus_error_run = 0
        self._stopping = stopping = threading.Event()
        self._wake.clear()
        if cfg.freeze_heap:
            self._hold_frozen_heap()
        try:
            self._start_thread(lambda: self._receive_loop(self._bus, stopping), "can-arm-rx")
            self._send_special(Special.ENABLE)
            self._wait_first_feedback(cfg.connect_timeout_s)
        except BaseException:
            self._shutdown(send_disable=True)
            raise
        self._start_thread(lambda: self._control_loop(stopping), "can-arm-control")

    def _driver_close(self) -> None:
        self._shutdown(send_disable=True)

    def _driver_enable(self) -> None:
        self._hold_motor = None
        with self._state_lock:
            age = time.monotonic() - self._measured.fresh_s
        silent = [j.motor_id for j, a in zip(self.joint_map.joints, age, strict=True)
                  if a > self.can_config.feedback_timeout_s]
        if silent:
            raise MotorNotAnsweringError(
                f"cannot enable: no fresh feedback from motor id(s) {silent} within "
                f"{self.can_config.feedback_timeout_s} s; check the drives and the bus, then try again")
        self._send_special(Special.ENABLE)
        self._enable_grace_until_s = time.monotonic() + max(2 * self._period_s, self.can_config.feedback_timeout_s)

    def _driver_disable(self) -> None:
        self._send_stop_frames()

    def _driver_write(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        """One command frame per motor, one try each; failures wait for the control thread's retries."""
        motor_p, motor_v = self.joint_map.to_motor(positions_rad, velocities_rad_s)
        cfg = self.can_config
        frames = []
        for i, (jm, codec) in enumerate(zip(self.joint_map.joints, self._codecs, strict=True)):
            encoded = codec.encode_command(MotorCommand(float(motor_p[i]), float(motor_v[i]), cfg.kp, cfg.kd))
            if encoded.clamped:
                self._report_clamp(jm.joint, jm.motor_id, encoded.clamped)
            frames.append((jm.motor_id, encoded.data))
        with self._send_lock:
            self._send_epoch += 1  # this round supersedes the retries of the last one
            epoch = self._send_epoch
        failed = self._send_round(frames, "commands_sent", yield_to_stop=True)
        self._retry = (epoch, failed) if failed else None

    def _send_round(self, frames: list[tuple[int, bytes]], counter: str,
                    yield_to_stop: bool = False) -> list[tuple[int, bytes, str]]:
        """One try per frame within one send timeout: each waits at most an equal share, and once the
        round's time is spent the rest are tried without waiting. Returns the failed frames and errors.

        yield_to_stop: give up the rest of the round when stop() is waiting for the front's lock (its
        own frames supersede these).
        """
        deadline = time.perf_counter() + self._send_timeout_s
        failed = []
        for motor_id, data in frames:
            if yield_to_stop and self._stop_waiting.is_set():
                break
            left = deadline - time.perf_counter()
            error = self._try_send(motor_id, data, min(self._try_timeout_s, max(left, 0.0)))
            if error is None:
                self.stats.count(counter)
            else:
                failed.append((motor_id, data, error))
        return failed

    def _driver_read(self) -> ArmState:
        with self._state_lock:
            p, v = self._measured.position.copy(), self._measured.velocity.copy()
            stamp = float(self._measured.fresh_s.min())
        q, qd = self.joint_map.to_joint(p, v)
        return ArmState(positions_rad=q, velocities_rad_s=qd, timestamp_s=stamp)

    def _driver_stop(self) -> None:
        self._cancel_retries()
        self._send_stop_frames()

    def _driver_tracking(self) -> Tracking:
        cfg = self.can_config
        return Tracking(lag_s=cfg.tracking_lag_s, max_sample_age_s=cfg.max_feedback_age_s + cfg.feedback_timeout_s)

    # ------------------------------------------------------------------ threads
    def _start_thread(self, target: Callable[[], None], name: str) -> None:
        priority = self.can_config.realtime_priority

        def run() -> None:
            if priority is not None:
                self.realtime_status[name] = _set_realtime(priority, name)
            target()

        thread = threading.Thread(target=run, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _shutdown(self, send_disable: bool) -> None:
        self._stopping.set()
        self._wake.set()
        current = threading.current_thread()
        for thread in self._threads:
            if thread is not current:
                thread.join(timeout=_JOIN_TIMEOUT_S)
                if thread.is_alive():  # a bus call that does not return: say so instead of hanging
                    log.warning("CAN thread %s did not stop within %s s; shutting the bus under it (connect() "
                                "refuses until it returns)", thread.name, _JOIN_TIMEOUT_S)
        # a thread still alive stays listed: connect() refuses while it lives
        self._threads = [t for t in self._threads if t.is_alive() and t is not current]
        try:
            if self._bus is not None:
                if send_disable:
                    self._send_special(Special.DISABLE, quiet=True)
                self._bus.shutdown()
                self._bus = None
        finally:  # a bus that fails to shut down must not leave the heap frozen
            self._release_heap()

    def _wait_first_feedback(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._state_lock:
                missing = ~np.isfinite(self._measured.fresh_s)
            if not missing.any():
                return
            time.sleep(0.002)
        with self._state_lock:
            missing = ~np.isfinite(self._measured.fresh_s)
        names = [f"motor id {j.motor_id} (joint '{j.joint}', feedback id {j.feedback_id})"
                 for j, m in zip(self.joint_map.joints, missing, strict=True) if m]
        if names:
            raise MotorNotAnsweringError(
                f"{', '.join(names)} never answered the enable frame within {timeout_s} s on "
                f"{self.can_config.interface}:{self.can_config.channel}; check power, wiring, bitrate and the ids "
                "in the calibration file")

    def _control_loop(self, stopping: threading.Event) -> None:
        deadline = time.perf_counter()
        while not stopping.is_set():
            self.tick_times_s.append(time.perf_counter())
            try:
                self._tick()
                self._retry_failed(stopping)
            except Exception as exc:  # the loop must survive anything a period throws
                log.exception("CAN control period failed")
                self._request_fault(f"control loop error: {exc!r}")
            self._period_done()
            deadline = self._next_deadline(deadline)
            deadline = self._wait_until(deadline, stopping)

    def _retry_failed(self, stopping: threading.Event) -> None:
        """Retry the last round's failed frames with back-off, outside the front's lock, within the budget.

        Gives up quietly when a newer round or a stop supersedes them; faults the arm when a frame
        still fails after `send_retries` retries or when the budget runs out.
        """
        pending, self._retry = self._retry, None
        if pending is None:
            return
        epoch, frames = pending
        cfg = self.can_config
        deadline = time.perf_counter() + self._retry_budget_s
        for motor_id, data, error in frames:
            tries = 1
            sent = False
            for attempt in range(cfg.send_retries):
                wait = cfg.send_backoff_s * 2**attempt
                left = deadline - time.perf_counter() - wait
                if left <= 0:  # the budget is spent: one last try without waiting, then give up
                    wait, left = 0.0, 0.0
                if wait > 0 and stopping.wait(wait):  # sleeps with no lock held; close() cuts it short
                    return
                with self._send_lock:
                    if self._send_epoch != epoch:
                        return
                    result = self._try_send(motor_id, data, min(self._try_timeout_s, left), locked=True)
                tries += 1
                if result is None:
                    sent = True
                    self.stats.count("commands_sent")
                    break
                error = result
                if left == 0.0:
                    break
            if not sent:
                with self._lock, self._send_lock:
                    superseded = self._send_epoch != epoch
                if not superseded:
                    with self._lock:
                        self._fault_if(
                            f"sending to motor id {motor_id} failed {tries} times within "
                            f"{self._retry_budget_s * 1e3:.2f} ms (last: {error}); the bus may be off or its "
                            "buffer full: check the wiring and the interface, then reset_fault()")
                return

    def _cancel_retries(self) -> None:
        with self._send_lock:
            self._send_epoch += 1

    def _wait_until(self, deadline: float, stopping: threading.Event) -> float:
        """Sleep until `deadline` (perf_counter) and return the next period's start.

        Re-phased by stop() (the next period starts one period after it) and woken at the instant the
        feedback watchdog expires (checked then, so stop frames do not wait for the next period).
        """
        while not stopping.is_set():
            now = time.perf_counter()
            if now >= deadline:
                break
            wait = deadline - now
            remaining = self._watchdog_remaining_s()
            watchdog_first = remaining is not None and remaining < wait
            if watchdog_first:
                wait = max(remaining, 0.0) + _WATCHDOG_WAKE_SLACK_S
            if self._wake.wait(wait):
                self._wake.clear()  # stop() just sent this period's frames: keep whole periods apart
                deadline = time.perf_counter() + self._period_s
                continue
            if watchdog_first:
                with self._lock:
                    self._fault_if(self._watchdog_reason())
        return deadline

    def _tick(self) -> None:
        """One period: requested fault or watchdog -> fault(); else stream (ACTIVE, braking) or stop frames."""
        with self._lock:  # the front's lock: status cannot change between the decision and the frames
            if self._fault_if(self._take_pending_fault() or self._watchdog_reason()):
                return
            braking = self.status is ArmStatus.FAULT and self._stopped and self.is_moving
            if self.status is ArmStatus.ACTIVE or braking:
                self._control_step(monitor=True)  # the period observers run after _tick
                self._fault_if(self._take_pending_fault())
            else:
                self._send_stop_frames()

    def _watch_armed(self) -> bool:
        """The feedback watchdog runs while connected, except in a FAULT raised by fault()."""
        return self.status is not ArmStatus.DISCONNECTED and not (self.status is ArmStatus.FAULT
                                                                   and not self._stopped)

    def _fault_if(self, reason: str | None) -> bool:
        """fault(reason) when there is a reason and the watchdog is armed; True if it faulted."""
        if reason is None or not self._watch_armed():
            return False
        self.fault(reason)  # the front calls _driver_stop(): the stop frames leave now
        return True

    def _watchdog_remaining_s(self) -> float | None:
        """Seconds until the oldest motor feedback exceeds the timeout (None while not armed)."""
        if not self._watch_armed():
            return None
        with self._state_lock:
            oldest = float(self._measured.fresh_s.min())
        return oldest + self.can_config.feedback_timeout_s - time.monotonic()

    def stop(self, reason: str = "stop() called") -> None:
        """The front's stop() (brake to rest, latch), and the first period of the stop response sent now,
        from the caller's thread: the first braking setpoint (or the stop_mode frames when already at
        rest) leaves before stop() returns instead of up to one period later. Once at rest, the
        control thread sends the stop_mode frames."""
        self._stop_waiting.set()  # the control thread's round gives way: stop() waits one try, not a round
        with self._lock:
            self._stop_waiting.clear()
            was_running = self.status in (ArmStatus.ACTIVE, ArmStatus.INACTIVE)
            self._cancel_retries()
            super().stop(reason)
            if not (was_running and self._bus is not None):
                return
            if self.is_moving:
                self._control_step(monitor=False)  # the braking setpoint first; the next period checks
            else:
                self._send_stop_frames()
            self._wake.set()  # the control thread's next period starts one period from now

    def _watchdog_reason(self) -> str | None:
        if not self._watch_armed():
            return None
        with self._state_lock:
            age = time.monotonic() - self._measured.fresh_s
        silent = age > self.can_config.feedback_timeout_s
        if not silent.any():
            return None
        ids = [j.motor_id for j, s in zip(self.joint_map.joints, silent, strict=True) if s]
        return (f"feedback watchdog: no fresh feedback from motor id(s) {ids} for more than "
                f"{self.can_config.feedback_timeout_s} s; check the bus and the drives, then reset_fault()")

    # ------------------------------------------------------------------ receive path
    def _receive_loop(self, bus: can.BusABC | None, stopping: threading.Event) -> None:
        assert bus is not None
        while not stopping.is_set():
            try:
                msg = bus.recv(timeout=self.can_config.recv_poll_s)
            except (can.CanError, OSError) as exc:
                if stopping.is_set():
                    return
                self.stats.count("bus_errors")
                self._count_bus_error(f"receive error: {exc}")
                time.sleep(self.can_config.recv_poll_s)
                continue
            if msg is not None and not stopping.is_set():  # a frame of a closed connection is not ours
                try:
                    self._on_frame(msg)
                except Exception:  # a frame must never stop the receive loop
                    log.exception("unexpected error handling a CAN frame")
                    self.stats.count("decode_errors")
                finally:
                    # counted once handled: whoever sees the count change also sees the frame's outcome
                    self.stats.count("frames_received")

    def _count_bus_error(self, what: str) -> None:
        self._bus_error_run += 1
        if self._bus_error_run >= self.can_config.max_bus_errors:
            self._request_fault(f"{self._bus_error_run} bus errors in a row (last: {what}); check wiring, "
                                "termination and bitrate")

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.stats.count("error_frames")
            self._count_bus_error("error frame")
            return
        self._bus_error_run = 0  # a frame arrived: the bus works
        if msg.is_fd and not self._fd:
            self._on_unexpected_fd(msg)
            return
        if msg.arbitration_id in self._command_ids and not (msg.is_extended_id or msg.is_remote_frame):
            self._on_command_frame(msg)
            return
        routes = self._routes.get(msg.arbitration_id)
        if msg.is_remote_frame or msg.is_extended_id or routes is None:
            self.stats.count("ignored_frames")
            return
        data = bytes(msg.data)
        match = None
        for id_in_frame, joint in routes:
            try:
                fb = self._codecs[joint].decode_feedback(data)
            except FrameError:
                continue
            if fb.motor_id == id_in_frame:
                match = (joint, fb)
                break
        if match is None:
            self.stats.count("decode_errors")
            return
        self._accept(msg, *match)

    def _on_unexpected_fd(self, msg: can.Message) -> None:
        self.stats.count("ignored_frames")
        if not self._warned_fd:
            self._warned_fd = True
            log.warning("a CAN FD frame arrived on id 0x%03X but this arm is configured for classic CAN: FD frames "
                        "are not taken as feedback. If the drives send FD, set fd=True (deploy: the bus settings)",
                        msg.arbitration_id)

    def _on_command_frame(self, msg: can.Message) -> None:
        """A frame on a motor's command id: our own echo, or another master's frame (fault)."""
        data = bytes(msg.data)
        if not msg.is_rx:
            self.stats.count("own_echoes")
            return
        self.stats.count("foreign_commands")
        joint = self.joint_map.joints[self.joint_map.motor_ids.index(msg.arbitration_id)].joint
        self._request_fault(
            f"a frame this arm did not send is on motor id {msg.arbitration_id}'s command id "
            f"0x{msg.arbitration_id:03X} (joint '{joint}', data {data.hex()}): another master is on the bus; "
            "disconnect it, then reset_fault() (an interface that echoes this arm's own frames must mark them "
            "is_rx=False, as python-can's virtual and socketcan buses do)")

    def _accept(self, msg: can.Message, joint: int, fb: Feedback) -> None:
        bus_ts = msg.timestamp if msg.timestamp > 0 else time.time()
        jm = self.joint_map.joints[joint]
        with self._state_lock:
            m = self._measured
            if abs(time.time() - bus_ts) > self.can_config.max_feedback_age_s:
                self.stats.count("stale")
                return
            if bus_ts <= m.bus_ts[joint]:
                self.stats.count("reordered")
                return
            if np.isfinite(m.bus_ts[joint]):
                reach = self._speed_limit[joint] * (bus_ts - m.bus_ts[joint]) + self._position_slack[joint]
                if abs(fb.position_rad - m.position[joint]) > reach:
                    self.stats.count("implausible")
                    m.implausible_run[joint] += 1
                    if m.implausible_run[joint] >= _IMPLAUSIBLE_IN_A_ROW:
                        self._request_fault(
                            f"motor id {jm.motor_id} (joint '{jm.joint}') reported {fb.position_rad:.4f} rad "
                            f"{m.implausible_run[joint]} times in a row, {abs(fb.position_rad - m.position[joint]):.4f}"
                            f" rad from its last plausible reading {m.position[joint]:.4f} rad: its zero was reset or "
                            "its feedback is forged; check the drive, then reset_fault()")
                    return
            m.implausible_run[joint] = 0
            m.position[joint], m.velocity[joint], m.torque[joint] = fb.position_rad, fb.velocity_rad_s, fb.torque_nm
            if fb.temperature_c is not None:
                m.temperature[joint] = fb.temperature_c
            m.bus_ts[joint] = bus_ts
            m.fresh_s[joint] = time.monotonic()
        self.stats.count("feedback_accepted")
        if fb.fault is not None:
            self._request_fault(f"motor id {jm.motor_id} (joint '{jm.joint}') reports {fb.fault}")
        elif (fb.enabled is False and self.status is ArmStatus.ACTIVE
              and time.monotonic() > self._enable_grace_until_s):
            self._request_fault(f"motor id {jm.motor_id} (joint '{jm.joint}') reports it is disabled")

    # ------------------------------------------------------------------ sending
    def _try_send(self, arbitration_id: int, data: bytes, timeout_s: float, locked: bool = False) -> str | None:
        """One try to send a frame, waiting at most `timeout_s` for the bus; None when sent, else the error.

        locked: the caller holds `_send_lock` already.
        """
        bus = self._bus
        if bus is None:
            return "bus closed"
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, is_fd=self._fd,
                          bitrate_switch=self._bitrate_switch)
        with contextlib.nullcontext() if locked else self._send_lock:
            try:
                bus.send(msg, timeout=timeout_s)
            except (can.CanError, OSError) as exc:
                self.stats.count("send_failures")
                return str(exc) or type(exc).__name__
        return None

    def _send_special(self, kind: Special, quiet: bool = False) -> None:
        """Enable/disable every motor: up to send_retries + 1 tries each, at once (no back-off: it may run
        under the front's lock). Raises CanError naming the motor unless quiet (then logs a WARNING)."""
        tries = self.can_config.send_retries + 1
        for jm, codec in zip(self.joint_map.joints, self._codecs, strict=True):
            for _ in range(tries):
                error = self._try_send(jm.motor_id, codec.special_frame(kind), self._try_timeout_s)
                if error is None:
                    break
            else:
                message = (f"sending {kind.name} to motor id {jm.motor_id} (joint '{jm.joint}') failed {tries} "
                           f"times (last: {error}); the bus may be off or its buffer full")
                if not quiet:
                    raise CanError(message)
                log.warning("%s", message)

    def _send_stop_frames(self) -> None:
        """The stop action of `stop_mode` for every motor; never raises (failures are counted)."""
        if self._bus is None:
            return
        _STOP_ACTIONS[self.can_config.stop_mode](self)

    def _stop_disable(self) -> None:
        self._send_stops([(jm.motor_id, codec.special_frame(Special.DISABLE))
                          for jm, codec in zip(self.joint_map.joints, self._codecs, strict=True)])

    def _stop_hold(self) -> None:
        # hold where the stop found the arm: re-reading the pose every period would let the drives'
        # tracking error under load accumulate, and the arm would creep (e.g. sink under gravity)
        if self._hold_motor is None:
            with self._state_lock:
                self._hold_motor = self._measured.position.copy()
        held = self._hold_motor
        cfg = self.can_config
        self._send_stops([(jm.motor_id, codec.encode_command(MotorCommand(float(p), 0.0, cfg.kp, cfg.kd)).data)
                          for jm, codec, p in zip(self.joint_map.joints, self._codecs, held, strict=True)])

    def _send_stops(self, frames: list[tuple[int, bytes]]) -> None:
        # one round, no retries: stop frames go out again every period, and retrying one motor on a
        # failing bus would keep the others' stop frames (and the front's lock) waiting
        for motor_id, _, error in self._send_round(frames, "stop_frames_sent"):
            log.warning("stop frame to motor id %d not sent: %s", motor_id, error)

    def _report_clamp(self, joint: str, motor_id: int, fields: tuple[str, ...]) -> None:
        # the count goes last: a thread that sees it change also sees the warning and the record
        if (joint, fields) not in self._warned_clamps:
            self._warned_clamps.add((joint, fields))
            log.warning("joint '%s' (motor id %d): command field(s) %s clamped to the motor model's range",
                        joint, motor_id, ", ".join(fields))
        self.last_codec_clamp = CodecClamp(joint, motor_id, fields)
        self.stats.count("codec_clamps")


_STOP_ACTIONS: dict[str, Callable[[CanArm], None]] = {
    "disable": CanArm._stop_disable,
    "hold": CanArm._stop_hold,
}


def _set_realtime(priority: int, name: str) -> str:
    """`hal.realtime.request_fifo` for the calling thread; logs a WARNING where the OS refuses. Returns what
    the thread got ("SCHED_FIFO <priority>" or "refused: <reason>")."""
    got = request_fifo(priority)
    if got.startswith("refused"):
        log.warning("thread %s: real-time priority %d %s; running with normal scheduling "
                    "(grant CAP_SYS_NICE or an rtprio limit to use it)", name, priority, got)
    return got


def _validate_config(cfg: CanArmConfig) -> None:
    """Raise CanConfigError naming the bad field."""
    if cfg.stop_mode not in _STOP_ACTIONS:
        raise CanConfigError(f"stop_mode '{cfg.stop_mode}' is not valid; choose one of {sorted(_STOP_ACTIONS)}")
    for name in ("feedback_timeout_s", "connect_timeout_s", "max_feedback_age_s", "recv_poll_s"):
        value = getattr(cfg, name)
        if not (math.isfinite(value) and value > 0):
            raise CanConfigError(f"{name} must be a positive number of seconds, got {value!r}")
    if isinstance(cfg.send_retries, bool) or not isinstance(cfg.send_retries, int) or cfg.send_retries < 0:
        raise CanConfigError(f"send_retries must be an integer >= 0, got {cfg.send_retries!r}")
    if not (math.isfinite(cfg.send_backoff_s) and cfg.send_backoff_s >= 0):
        raise CanConfigError(f"send_backoff_s must be a non-negative number of seconds, got {cfg.send_backoff_s!r}")
    if cfg.send_timeout_s is not None and not (math.isfinite(cfg.send_timeout_s) and cfg.send_timeout_s > 0):
        raise CanConfigError(f"send_timeout_s must be a positive number of seconds or None, got {cfg.send_timeout_s!r}")
    if cfg.send_retry_budget_s is not None and not (math.isfinite(cfg.send_retry_budget_s)
                                                    and cfg.send_retry_budget_s >= 0):
        raise CanConfigError("send_retry_budget_s must be a non-negative number of seconds or None, got "
                             f"{cfg.send_retry_budget_s!r}")
    if not (math.isfinite(cfg.tracking_lag_s) and cfg.tracking_lag_s >= 0):
        raise CanConfigError(f"tracking_lag_s must be a non-negative number of seconds, got {cfg.tracking_lag_s!r}")
    if cfg.realtime_priority is not None and not 1 <= cfg.realtime_priority <= 99:
        raise CanConfigError(f"realtime_priority must be in 1..99 (SCHED_FIFO) or None, got {cfg.realtime_priority}")
    if not isinstance(cfg.freeze_heap, bool):
        raise CanConfigError(f"freeze_heap must be True or False, got {cfg.freeze_heap!r}")
    if cfg.mode_check not in _MODE_CHECKS:
        raise CanConfigError(f"mode_check {cfg.mode_check!r} is not valid; choose one of {list(_MODE_CHECKS)}")
    if not (math.isfinite(cfg.mode_probe_timeout_s) and cfg.mode_probe_timeout_s > 0):
        raise CanConfigError("mode_probe_timeout_s must be a positive number of seconds, got "
                             f"{cfg.mode_probe_timeout_s!r}")
    validate_fd(cfg)
    if cfg.max_bus_errors < 1:
        raise CanConfigError(f"max_bus_errors must be >= 1, got {cfg.max_bus_errors}")


def validate_fd(cfg: CanArmConfig) -> None:
    """Raise CanConfigError for FD settings without fd=True or a data bitrate below the nominal one."""
    if not isinstance(cfg.fd, bool):
        raise CanConfigError(f"fd must be True or False, got {cfg.fd!r}")
    if not cfg.fd and (cfg.data_bitrate is not None or cfg.bitrate_switch is not None):
        raise CanConfigError("data_bitrate and bitrate_switch are CAN FD settings: set fd=True too, or drop them "
                             f"(got data_bitrate={cfg.data_bitrate!r}, bitrate_switch={cfg.bitrate_switch!r})")
    if cfg.bitrate_switch is not None and not isinstance(cfg.bitrate_switch, bool):
        raise CanConfigError(f"bitrate_switch must be True, False or None, got {cfg.bitrate_switch!r}")
    for name in ("bitrate", "data_bitrate"):
        value = getattr(cfg, name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value <= 0):
            raise CanConfigError(f"{name} must be a positive integer in bit/s or None, got {value!r}")
    if cfg.data_bitrate is not None and cfg.bitrate is not None and cfg.data_bitrate < cfg.bitrate:
        raise CanConfigError(f"data_bitrate ({cfg.data_bitrate} bit/s) is below bitrate ({cfg.bitrate} bit/s): the "
                             "FD data phase runs at the nominal rate or faster (e.g. bitrate=1000000, "
                             "data_bitrate=5000000)")


def _check_gains(cfg: CanArmConfig, jmap: JointMap) -> None:
    for jm in jmap.joints:
        for key, value in (("kp", cfg.kp), ("kd", cfg.kd)):
            lo, hi = jm.motor_model.range_of(key)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise CanConfigError(f"{key}={value} is outside motor model '{jm.motor_model.name}' range "
                                     f"[{lo}, {hi}] (joint '{jm.joint}'); choose a gain inside it")


def _send_budgets(cfg: CanArmConfig, period_s: float) -> tuple[float, float]:
    """(send timeout, retry budget) [s], defaults resolved; raises CanConfigError unless both fit in a period."""
    timeout = period_s / 2 if cfg.send_timeout_s is None else cfg.send_timeout_s
    budget = period_s / 2 if cfg.send_retry_budget_s is None else cfg.send_retry_budget_s
    if timeout + budget > period_s * (1 + 1e-9):
        raise CanConfigError(
            f"send_timeout_s ({timeout * 1e3:.3f} ms) + send_retry_budget_s ({budget * 1e3:.3f} ms) exceed one "
            f"control period ({period_s * 1e3:.3f} ms): a period's frames and their retries must fit in it; "
            "lower them or the control rate")
    return timeout, budget
