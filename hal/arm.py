"""The one arm interface: `Arm`, the shared safety and smoothing front every backend inherits.

Template method: the public methods hold every check once (lifecycle, shape and finiteness,
per-command step cap, joint-limit clamp, command watchdog, stop latch) and the ruckig
smoother; a backend implements only the `_driver_*` hooks and `_advance()`.

Motion monitor (`hal.monitor`): every control period, before the next setpoint, the measured
pose is checked against the joint limits (+ `MonitorConfig.limit_margin_rad`), against the
setpoints the drive can have been following (following-error window, as CiA 402's 0x6065/0x6066)
and for jumps the velocity limit makes impossible; a violation is a `fault()`, which stops the
arm. Backends declare how they move (`_driver_tracking()`: feedback latency, whether setpoints are
reached within the period) so the windows fit each of them.

Threading: a threaded backend (CAN) runs `control_step()` in its own thread while the caller
sends commands. All front state (status, goal, smoother) is guarded by one re-entrant lock.
Driver hooks other than `_driver_connect` and `_driver_close` run with that lock held, so they
must not wait for the control thread; those two run without it (they may start/join it).
"""

from __future__ import annotations

import logging
import math
import numbers
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np

from hal.camera import Camera
from hal.errors import (
    ArmConfigError,
    ArmFaultError,
    ArmNotActiveError,
    ArmStoppedError,
    InvalidCommandError,
    NotConnectedError,
    SettleTimeoutError,
)
from hal.monitor import MonitorConfig, MotionMonitor, Tracking
from hal.smoothing import JointSmoother
from hal.types import ArmState, ArmStatus
from robots.description import RobotDescription

log = logging.getLogger(__name__)


# How a new goal reaches the driver: streamed by the smoother, or written at once.
MOTION_MODES = ("smooth", "direct")


@dataclass(frozen=True)
class ArmConfig:
    """Settings of the shared front.

    control_rate_hz: control periods per second (the smoother's dt = 1 / rate).
    max_step_rad: per-command cap on |delta| of each joint in `send_joint_delta`.
    command_timeout_s: command watchdog; no command for this long while the smoother is still
        moving -> `stop()` (None: off). Counted in control periods, i.e. arm time; `settle()`
        feeds it. In "direct" mode nothing streams, so there is nothing for it to stop.
    motion: "smooth" (ruckig streams setpoints) or "direct" (the goal is written at once).
    settle_tolerance_rad / settle_velocity_rad_s: `settle()` is done when every joint is this
        close to the goal and this slow.
    monitor: windows of the motion monitor (hal.monitor.MonitorConfig).
    """

    control_rate_hz: float = 250.0
    max_step_rad: float = math.radians(10.0)
    command_timeout_s: float | None = None
    motion: str = "smooth"
    settle_tolerance_rad: float = 1e-3
    settle_velocity_rad_s: float = 1e-2
    monitor: MonitorConfig = field(default_factory=MonitorConfig)

    def __post_init__(self) -> None:
        positive = {
            "control_rate_hz": self.control_rate_hz,
            "max_step_rad": self.max_step_rad,
            "settle_tolerance_rad": self.settle_tolerance_rad,
            "settle_velocity_rad_s": self.settle_velocity_rad_s,
        }
        if self.command_timeout_s is not None:
            positive["command_timeout_s"] = self.command_timeout_s
        for key, value in positive.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ArmConfigError(f"ArmConfig.{key} must be a positive finite number, got {value!r}")
        if self.motion not in MOTION_MODES:
            raise ArmConfigError(
                f"unknown ArmConfig.motion {self.motion!r}; valid: {', '.join(MOTION_MODES)}"
            )
        if not isinstance(self.monitor, MonitorConfig):
            raise ArmConfigError(f"ArmConfig.monitor must be a hal.monitor.MonitorConfig, got {self.monitor!r}")

    @property
    def dt_s(self) -> float:
        """One control period [s]."""
        return 1.0 / self.control_rate_hz


@dataclass(frozen=True)
class ClampInfo:
    """What the last command asked for and what it got.

    requested_rad: the goal the command asked for (old goal + delta, or the positions).
    applied_rad: the goal actually set. step_capped / limit_clamped: joint indices that hit
    the per-command step cap / a joint limit.
    """

    requested_rad: np.ndarray
    applied_rad: np.ndarray
    step_capped: tuple[int, ...]
    limit_clamped: tuple[int, ...]

    def describe(self) -> str:
        """A one-line human-readable summary."""
        parts = []
        if self.step_capped:
            parts.append(f"step cap on joints {list(self.step_capped)}")
        if self.limit_clamped:
            parts.append(f"joint limit on joints {list(self.limit_clamped)}")
        return (
            f"command clamped ({'; '.join(parts)}): requested {np.round(self.requested_rad, 4).tolist()} rad, "
            f"applied {np.round(self.applied_rad, 4).tolist()} rad"
        )


class ArmFront(Protocol):
    """What the application uses of an arm, wherever its control loop runs: `Arm` (a backend in this
    process) and `hal.process_arm.ProcessArm` (a control process of its own) both are one. Units and
    errors as in `Arm`."""

    description: RobotDescription
    config: ArmConfig
    camera: Camera | None

    @property
    def status(self) -> ArmStatus: ...

    @property
    def fault_reason(self) -> str | None: ...

    @property
    def n_joints(self) -> int: ...

    @property
    def goal_rad(self) -> np.ndarray: ...

    @property
    def is_moving(self) -> bool: ...

    def connect(self) -> ArmFront: ...

    def enable(self) -> None: ...

    def disable(self) -> None: ...

    def close(self) -> None: ...

    def read_state(self) -> ArmState: ...

    def send_joint_delta(self, delta: np.ndarray) -> np.ndarray: ...

    def send_joint_positions(self, positions: np.ndarray) -> np.ndarray: ...

    def settle(self, timeout_s: float = 5.0) -> ArmState: ...

    def stop(self, reason: str = "stop() called") -> None: ...

    def reset_fault(self) -> None: ...

    def __enter__(self) -> ArmFront: ...

    def __exit__(self, *exc: object) -> None: ...


class EnabledWhileInside(ABC):
    """`with arm:` connects and enables the arm, and closes it on the way out (also when enabling raises)."""

    @abstractmethod
    def connect(self) -> EnabledWhileInside:
        """Connect (no-op when connected)."""

    @abstractmethod
    def enable(self) -> None:
        """Enable the drives."""

    @abstractmethod
    def close(self) -> None:
        """Close (idempotent)."""

    def __enter__(self: _A) -> _A:
        self.connect()
        try:
            self.enable()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_A = TypeVar("_A", bound=EnabledWhileInside)


class Arm(EnabledWhileInside):
    """A robot arm behind one interface; see the module doc and `hal/arm_spec` notes.

    Lifecycle: DISCONNECTED -(connect)-> INACTIVE -(enable)-> ACTIVE -(disable)-> INACTIVE;
    stop()/fault() -> FAULT -(reset_fault)-> INACTIVE; close() from anywhere -> DISCONNECTED.
    """

    def __init__(
        self,
        description: RobotDescription,
        config: ArmConfig | None = None,
        camera: Camera | None = None,
    ) -> None:
        self.description = description
        self.config = config if config is not None else ArmConfig()
        self.camera = camera
        self.status = ArmStatus.DISCONNECTED
        self.fault_reason: str | None = None
        self.last_clamp: ClampInfo | None = None
        self.lower_rad = description.lower.copy()
        self.upper_rad = description.upper.copy()
        self._goal = np.clip(description.home, self.lower_rad, self.upper_rad)
        self._stopped = False  # FAULT came from stop(): latched, the smoother brakes to rest
        self._periods_since_command = 0
        self._hold_rad: np.ndarray | None = None  # direct mode: where stop() froze the arm
        self._lock = threading.RLock()
        self._connect_lock = threading.Lock()
        self._smoother = JointSmoother(
            self.config.dt_s,
            description.max_velocity,
            description.max_acceleration,
            description.max_jerk,
            self.lower_rad,
            self.upper_rad,
        )
        self._periods = 0  # control periods run: the default monitor clock
        self._monitor: MotionMonitor | None = None  # built at enable(), when the backend's tracking is known
        self._period_observers: list[Callable[[], None]] = []

    # ------------------------------------------------------------------ properties
    @property
    def n_joints(self) -> int:
        """Number of joints."""
        return self.description.n_joints

    @property
    def goal_rad(self) -> np.ndarray:
        """The current (clamped) joint goal [rad]."""
        with self._lock:
            return self._goal.copy()

    @property
    def is_moving(self) -> bool:
        """True while the smoother is still streaming towards the goal (or braking)."""
        with self._lock:
            return self.config.motion == "smooth" and not self._smoother.done

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> Arm:
        """DISCONNECTED -> INACTIVE: open the driver and the camera. No-op when connected."""
        # a lock of its own: the driver's threads may need the front's lock while the bus opens
        with self._connect_lock:
            with self._lock:
                if self.status is not ArmStatus.DISCONNECTED:
                    return self
            self._driver_connect()
            try:
                if self.camera is not None:
                    self.camera.open()
            except BaseException:
                self._driver_close()
                raise
            with self._lock:
                self.status = ArmStatus.INACTIVE
                self.fault_reason = None
                self._stopped = False
        return self

    def enable(self) -> None:
        """INACTIVE -> ACTIVE: enable the drives; goal and smoother start from the measured state.

        Raises NotConnectedError, ArmStoppedError/ArmFaultError (call reset_fault() first), or
        ArmFaultError when the measured pose is further outside the limits than max_step_rad.
        """
        with self._lock:
            if self.status is ArmStatus.ACTIVE:
                return
            self._require_connected("enable()")
            self._raise_if_fault("enable()")
            self._driver_enable()
            self._resync()
            self.status = ArmStatus.ACTIVE

    def _resync(self) -> None:
        """Restart goal and smoother from the measured state (e.g. after a backend teleports the arm).

        Raises ArmFaultError when the measured pose is further outside the limits than max_step_rad.
        """
        with self._lock:
            state = self._driver_read()
            start = self._start_pose(state.positions_rad)
            self._goal = start
            self._hold_rad = None
            self._smoother.reset(start, np.asarray(state.velocities_rad_s, dtype=np.float64))
            self._periods_since_command = 0
            self.last_clamp = None
            if self._monitor is None:
                d = self.description
                self._monitor = MotionMonitor(tuple(d.joint_names), self.lower_rad, self.upper_rad, d.max_velocity,
                                              self.config.dt_s, self._driver_tracking(), self.config.monitor)
            self._monitor.reset(self._monitor_now_s(), start, state.positions_rad, self._sample_times_s(state))

    def disable(self) -> None:
        """ACTIVE -> INACTIVE: disable the drives. No-op when INACTIVE; FAULT stays FAULT."""
        with self._lock:
            self._require_connected("disable()")
            if self.status is ArmStatus.INACTIVE:
                return
            self._driver_disable()
            if self.status is ArmStatus.ACTIVE:
                self.status = ArmStatus.INACTIVE
            # forget the unfinished motion: nothing may resume it (a later stop() must not "brake" through it)
            here = np.clip(np.asarray(self._driver_read().positions_rad, dtype=np.float64), self.lower_rad,
                           self.upper_rad)
            self._goal = here
            self._smoother.reset(here, np.zeros(self.n_joints))

    def close(self) -> None:
        """Any state -> DISCONNECTED: close the driver and the camera. Idempotent.

        Serialised with connect(): a close() during a connect() waits for it, then closes.
        """
        with self._connect_lock:
            with self._lock:
                if self.status is ArmStatus.DISCONNECTED:
                    return
                self.status = ArmStatus.DISCONNECTED  # control_step() stops writing from here on
            try:
                self._driver_close()
            finally:
                if self.camera is not None:
                    self.camera.close()

    # ------------------------------------------------------------------ feedback
    def read_state(self) -> ArmState:
        """Measured positions [rad], velocities [rad/s] and timestamp [s]. Raises NotConnectedError."""
        with self._lock:
            self._require_connected("read_state()")
            return self._driver_read()

    # ------------------------------------------------------------------ commands
    def send_joint_delta(self, delta: np.ndarray) -> np.ndarray:
        """Move the goal by `delta` [rad] (one value per joint); returns the delta actually applied.

        Each component is capped to +-max_step_rad, then the goal is clamped to the joint
        limits; a clamp is logged (WARNING) and kept in `last_clamp`. Raises
        InvalidCommandError (wrong shape, NaN/inf: the arm holds), NotConnectedError,
        ArmNotActiveError, ArmStoppedError/ArmFaultError.
        """
        with self._lock:
            self._require_active("send_joint_delta()")
            d = self._validated(delta, "delta")
            capped = np.clip(d, -self.config.max_step_rad, self.config.max_step_rad)
            old = self._goal.copy()
            step_capped = tuple(np.flatnonzero(capped != d).tolist())
            self._set_goal(old + d, old + capped, step_capped)
            return self._goal - old

    def send_joint_positions(self, positions: np.ndarray) -> np.ndarray:
        """Set an absolute goal [rad]; returns the goal actually set (clamped to the limits).

        Same checks and errors as `send_joint_delta`, without the step cap.
        """
        with self._lock:
            self._require_active("send_joint_positions()")
            q = self._validated(positions, "positions")
            self._set_goal(q, q, ())
            return self._goal.copy()

    def settle(self, timeout_s: float = 5.0) -> ArmState:
        """Let control periods pass until the arm is at its goal and at rest; returns that state.

        `timeout_s` is arm time (control periods x dt). Waiting here feeds the command watchdog.
        Raises ArmFaultError/ArmStoppedError if
        the arm faults meanwhile, SettleTimeoutError when time runs out, and the lifecycle errors.
        """
        max_periods = math.ceil(timeout_s * self.config.control_rate_hz)
        for _ in range(max_periods + 1):
            state = self.poll_settled()
            if state is not None:
                return state
            self._advance()
        with self._lock:
            raise SettleTimeoutError(settle_timeout_message(timeout_s, self._goal, self._driver_read()))

    def poll_settled(self) -> ArmState | None:
        """One look of `settle()`: the measured state when the arm is at its goal and at rest, else None.

        A caller polling this is alive: it feeds the command watchdog. Raises the lifecycle errors of
        `settle()` (ArmFaultError/ArmStoppedError, ArmNotActiveError, NotConnectedError).
        """
        with self._lock:
            self._require_active("settle()")
            state = self._driver_read()
            if self._settled(state):
                return state
            self._periods_since_command = 0
            return None

    def stop(self, reason: str = "stop() called") -> None:
        """Brake to rest and latch FAULT: motion commands raise ArmStoppedError until reset_fault().

        No-op when disconnected; an existing fault keeps its reason.
        """
        with self._lock:
            if self.status is ArmStatus.DISCONNECTED:
                return
            if self.status is ArmStatus.FAULT:
                return
            was_active = self.status is ArmStatus.ACTIVE
            self.status = ArmStatus.FAULT
            self.fault_reason = reason
            self._stopped = True
            log.warning("arm '%s' stopped: %s", self.description.name, reason)
            if not was_active:
                return
            if self.config.motion == "smooth":
                self._smoother.brake()
            else:
                self._hold_rad = np.asarray(self._driver_read().positions_rad, dtype=np.float64).copy()
                self._write(self._hold_rad, np.zeros(self.n_joints))

    def reset_fault(self) -> None:
        """FAULT -> INACTIVE (call enable() again). No-op when not in FAULT. Raises NotConnectedError."""
        with self._lock:
            self._require_connected("reset_fault()")
            if self.status is not ArmStatus.FAULT:
                return
            self.status = ArmStatus.INACTIVE
            self.fault_reason = None
            self._stopped = False

    def fault(self, reason: str) -> None:
        """Enter FAULT (for watchdogs and backends) and run the driver's stop action. No-op if disconnected."""
        with self._lock:
            if self.status is ArmStatus.DISCONNECTED:
                return
            self.status = ArmStatus.FAULT
            self.fault_reason = reason
            self._stopped = False
            log.error("arm '%s' fault: %s", self.description.name, reason)
            self._driver_stop()

    def control_step(self) -> None:
        """One control period: command watchdog, smoother step, `_driver_write(positions, velocities)`.

        Writes while ACTIVE, and while braking after stop(); nothing otherwise. A driver write
        that raises puts the arm in FAULT and re-raises. Then the period observers run, in every state.
        """
        try:
            self._control_step(monitor=True)
        finally:
            self._period_done()

    def observe_periods(self, observer: Callable[[], None]) -> None:
        """Call `observer()` at the end of every control period, in every state, in the thread that runs the
        period (a threaded backend's control thread): e.g. to publish the state to another process. It must
        be quick; what it raises is logged and dropped."""
        self._period_observers.append(observer)

    def _period_done(self) -> None:
        """Run the period observers (`control_step()` does; a threaded backend whose period is more than
        the front's step calls it once at the end of each of its periods instead)."""
        for observer in self._period_observers:
            try:
                observer()
            except Exception:
                log.exception("a period observer of arm '%s' failed", self.description.name)

    def _control_step(self, monitor: bool) -> None:
        """control_step(); monitor=False skips the motion monitor (a stop response that must not wait for it)."""
        with self._lock:
            if self.status is ArmStatus.ACTIVE:
                self._periods_since_command += 1
                self._check_watchdog()
            elif not (self.status is ArmStatus.FAULT and self._stopped):
                return
            self._periods += 1
            if monitor and self._check_monitor():
                return
            if self.config.motion == "smooth":
                sp = self._smoother.step()
                target, velocity = sp.position, sp.velocity
            else:
                target = self._goal if self._hold_rad is None else self._hold_rad
                velocity = np.zeros(self.n_joints)
            try:
                self._write(target, velocity)
            except Exception as exc:
                self.fault(f"driver write failed: {exc}")
                raise

    def _check_monitor(self) -> bool:
        """Run the motion monitor on the measured state; fault() and True on a violation."""
        if self._monitor is None:
            return False
        state = self._driver_read()
        reason = self._monitor.check(state.positions_rad, self._sample_times_s(state))
        if reason is None:
            return False
        self.fault(reason)
        return True

    def _write(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        """Send one setpoint through the driver and record it for the motion monitor."""
        if self._monitor is not None:
            self._monitor.record(self._monitor_now_s(), np.asarray(positions_rad, dtype=np.float64))
        self._driver_write(positions_rad, velocities_rad_s)

    # ------------------------------------------------------------------ driver hooks
    @abstractmethod
    def _driver_connect(self) -> None:
        """Open the connection (bus, simulator). Called without the front's lock."""

    @abstractmethod
    def _driver_close(self) -> None:
        """Release everything `_driver_connect` opened. Called without the front's lock."""

    def _driver_enable(self) -> None:  # noqa: B027 - optional hook
        """Enable the drives (default: nothing to do)."""

    def _driver_disable(self) -> None:  # noqa: B027 - optional hook
        """Disable the drives (default: nothing to do)."""

    def _driver_stop(self) -> None:  # noqa: B027 - optional hook
        """Hardware-specific stop action on fault (default: nothing; the front stops writing)."""

    @abstractmethod
    def _driver_write(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        """Send one setpoint: positions [rad] and feed-forward velocities [rad/s]."""

    @abstractmethod
    def _driver_read(self) -> ArmState:
        """The latest measured state."""

    @abstractmethod
    def _advance(self) -> None:
        """Let one control period pass (synchronous: run control_step(); threaded: sleep dt)."""

    def _driver_tracking(self) -> Tracking:
        """How the measured pose follows the setpoints (default: reached within the period)."""
        return Tracking()

    def _monitor_now_s(self) -> float:
        """The monitor's clock [s]: control periods x dt by default (synchronous backends' arm time)."""
        return self._periods * self.config.dt_s

    def _driver_sample_times_s(self, state: ArmState) -> np.ndarray | None:
        """When each joint's measured sample was taken, on `_monitor_now_s`'s clock (None: now, all joints)."""
        return None

    def _sample_times_s(self, state: ArmState) -> np.ndarray:
        times = self._driver_sample_times_s(state)
        return np.full(self.n_joints, self._monitor_now_s()) if times is None else times

    # ------------------------------------------------------------------ internals
    def _require_connected(self, what: str) -> None:
        if self.status is ArmStatus.DISCONNECTED:
            raise NotConnectedError(
                f"{what} needs a connected arm; '{self.description.name}' is disconnected "
                "(call connect() or use `with arm:`)"
            )

    def _raise_if_fault(self, what: str) -> None:
        if self.status is not ArmStatus.FAULT:
            return
        if self._stopped:
            raise ArmStoppedError(
                f"{what} refused: the arm was stopped ({self.fault_reason}); "
                "the stop is latched: call reset_fault() then enable()"
            )
        raise ArmFaultError(
            f"{what} refused: the arm is in FAULT ({self.fault_reason}); call reset_fault() then enable()"
        )

    def _require_active(self, what: str) -> None:
        self._require_connected(what)
        self._raise_if_fault(what)
        if self.status is not ArmStatus.ACTIVE:
            raise ArmNotActiveError(f"{what} needs an enabled arm; it is {self.status.value}: call enable()")

    def _validated(self, values: np.ndarray, what: str) -> np.ndarray:
        """`values` as float64 radians; raises InvalidCommandError for anything but real numbers."""
        names = list(self.description.joint_names)
        refused = InvalidCommandError(
            f"{what} must be {self.n_joints} real numbers (one per joint {names}), got {values!r}; "
            "booleans, complex numbers and strings are refused; the arm holds")
        try:
            raw = np.asarray(values)
        except (TypeError, ValueError) as exc:
            raise refused from exc
        kind = raw.dtype.kind
        if kind == "O" or not isinstance(values, np.ndarray):  # Python objects: numpy would cast True to 1.0
            items = np.asarray(values, dtype=object).flat if kind != "O" else raw.flat
            if not all(isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_) for v in items):
                raise refused
        if kind not in "fiuO":
            raise refused
        try:
            x = raw.astype(np.float64)
        except (TypeError, ValueError) as exc:
            raise refused from exc
        if x.shape != (self.n_joints,):
            raise InvalidCommandError(
                f"{what} must have shape ({self.n_joints},) (one value per joint {names}), "
                f"got shape {x.shape}; the arm holds"
            )
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            raise InvalidCommandError(
                f"{what} has NaN/inf at joints {[names[i] for i in bad]}: {x.tolist()}; the arm holds"
            )
        return x

    def _set_goal(self, requested: np.ndarray, capped: np.ndarray, step_capped: tuple[int, ...]) -> None:
        goal = np.clip(capped, self.lower_rad, self.upper_rad)
        limit_clamped = tuple(np.flatnonzero(goal != capped).tolist())
        if step_capped or limit_clamped:
            previous = self.last_clamp
            self.last_clamp = ClampInfo(requested.copy(), goal.copy(), step_capped, limit_clamped)
            # a policy pressing against a limit repeats the same clamp every step: warn once per run of them
            repeated = previous is not None and (previous.step_capped, previous.limit_clamped) == (
                step_capped, limit_clamped)
            log.log(logging.DEBUG if repeated else logging.WARNING, "arm '%s': %s", self.description.name,
                    self.last_clamp.describe())
        else:
            self.last_clamp = None
        self._goal = goal
        self._periods_since_command = 0
        if self.config.motion == "smooth":
            self._smoother.set_goal(goal)
        else:
            self._write(goal, np.zeros(self.n_joints))

    def _start_pose(self, measured: np.ndarray) -> np.ndarray:
        """The measured pose as a start goal: clipped into the limits if at most max_step_rad outside."""
        q = np.asarray(measured, dtype=np.float64)
        clipped = np.clip(q, self.lower_rad, self.upper_rad)
        excess = np.abs(q - clipped)
        if np.any(excess > self.config.max_step_rad):
            bad = np.flatnonzero(excess > self.config.max_step_rad).tolist()
            raise ArmFaultError(
                f"cannot enable: joints {bad} measure {q[bad].tolist()} rad, outside the limits "
                f"{self.lower_rad[bad].tolist()} .. {self.upper_rad[bad].tolist()}; move them inside by hand"
            )
        if np.any(excess > 0):
            log.warning("measured pose slightly outside the limits; starting from %s rad", clipped.tolist())
        return clipped

    def _settled(self, state: ArmState) -> bool:
        at_goal = np.all(np.abs(np.asarray(state.positions_rad) - self._goal) <= self.config.settle_tolerance_rad)
        at_rest = np.all(np.abs(np.asarray(state.velocities_rad_s)) <= self.config.settle_velocity_rad_s)
        smooth_done = self.config.motion != "smooth" or self._smoother.done
        return bool(at_goal and at_rest and smooth_done)

    def _check_watchdog(self) -> None:
        timeout = self.config.command_timeout_s
        if timeout is None or not self.is_moving:
            return
        if self._periods_since_command * self.config.dt_s >= timeout:
            self.stop(f"command watchdog: no command for {timeout} s while moving")


def settle_timeout_message(timeout_s: float, goal_rad: np.ndarray, state: ArmState) -> str:
    """What `SettleTimeoutError` says: the goal and the measured pose, and what to check."""
    return (f"the arm did not settle within {timeout_s} s: goal {np.round(goal_rad, 4).tolist()} rad, "
            f"measured {np.round(state.positions_rad, 4).tolist()} rad; "
            "allow more time or check the drive (is it following its setpoints?)")


BackendFactory = Callable[[RobotDescription, ArmConfig], Arm]
"""A callable building an `Arm` backend from a description and a config (registries use it)."""
