"""`ProcessArm`: an arm whose control loop runs in a process of its own.

A real-time loop in Python holds its period only when no other thread of its interpreter can hold the
GIL at the wrong moment (docs/can.md, "Loop timing under load": one busy Python thread beside the loop
drops 250 Hz to 40 Hz; the loop alone in a real-time process holds p99 within 1 % of the period beside a
busy process). Policy inference, rendering and the camera are such threads, so the loop leaves them:

- the child process (started by `multiprocessing`'s forkserver where there is one, else spawn: no
  inherited threads or locks) builds the arm with `build()` (e.g. a `CanArm` on a bus opened by
  interface and channel) and runs it: front (limits, monitor, ruckig) and driver threads. It imports
  no torch and no renderer; with `realtime_priority` every one of its threads is SCHED_FIFO.
- commands (`enable`, `send_joint_delta`, `stop`, ...) go over a pipe and are answered, with the
  front's own exceptions, so its checks still raise in the caller;
- the state (status, measured positions and velocities, goal, whether it moves) is published by the
  child's control thread at the end of every period, and after every command, into shared memory under
  a sequence counter (a seqlock): `read_state()` never waits for the child's loop, and the loop never
  waits for a reader;
- failure: a dead parent closes the pipe; the child stops the arm (the front brakes it), waits for it to
  come to rest (at most `BRAKE_WAIT_S`) and closes it. A dead child reads as FAULT, naming its exit
  code, and every command raises ArmFaultError. The child's own watchdogs (the front's command
  watchdog, the driver's feedback watchdog) keep working whatever the parent does.

The camera stays in the parent (`camera`), opened by `connect()` and closed by `close()`. As with every
`multiprocessing` program, a script that connects a ProcessArm at import time needs the
`if __name__ == "__main__":` guard (the child imports the main module); the `reach-stack` command has it.
"""

from __future__ import annotations

import logging
import multiprocessing
import pickle
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

from hal.arm import Arm, ArmConfig, EnabledWhileInside, settle_timeout_message
from hal.camera import Camera
from hal.can.bus_driver import BusDriver
from hal.can.counters import Counters
from hal.errors import ArmFaultError, HalError, NotConnectedError, SettleTimeoutError
from hal.realtime import request_fifo
from hal.types import ArmState, ArmStatus
from robots.description import RobotDescription

log = logging.getLogger(__name__)

START_TIMEOUT_S = 60.0
"""How long `connect()` waits for the child to build and connect its arm [s] (a bus that must come up)."""
BRAKE_WAIT_S = 2.0
"""How long an orphaned child waits for its stopped arm to come to rest before it closes it [s]."""
CALL_TIMEOUT_S = 10.0
"""How long a command waits for the child's answer before the arm reads as FAULT [s]."""
_PRELOAD = ["numpy", "can", "hal.arm", "hal.can.arm", "hal.can.cia402.arm"]
_STATUSES = list(ArmStatus)
# shared block header (float64 slots): sequence, status, moving, timestamp [s], then positions, velocities, goal
_SEQ, _STATUS, _MOVING, _STAMP, _HEADER = 0, 1, 2, 3, 4


def _context() -> multiprocessing.context.BaseContext:
    """forkserver where the platform has it (a clean, preloaded server forks each child fast), else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")


class _StateBlock:
    """The shared-memory state of one arm, written by the child, read by the parent (a seqlock)."""

    def __init__(self, shm: SharedMemory, n_joints: int) -> None:
        self.shm = shm
        self.n = n_joints
        self.values = np.ndarray((_HEADER + 3 * n_joints,), dtype=np.float64, buffer=shm.buf)

    @staticmethod
    def size(n_joints: int) -> int:
        return 8 * (_HEADER + 3 * n_joints)

    def write(self, status: ArmStatus, moving: bool, state: ArmState | None, goal_rad: np.ndarray) -> None:
        """Publish one snapshot (one writer at a time: the child serialises its writers)."""
        v, n = self.values, self.n
        v[_SEQ] += 1.0  # odd: a write is under way
        v[_STATUS] = _STATUSES.index(status)
        v[_MOVING] = 1.0 if moving else 0.0
        if state is not None:
            v[_STAMP] = state.timestamp_s
            v[_HEADER:_HEADER + n] = state.positions_rad
            v[_HEADER + n:_HEADER + 2 * n] = state.velocities_rad_s
        v[_HEADER + 2 * n:] = goal_rad
        v[_SEQ] += 1.0  # even: consistent

    def read(self) -> np.ndarray:
        """A consistent copy of the block (retries while the child is writing). Raises NotConnectedError once
        the block is closed (a close() in another thread)."""
        while True:
            if self.values.size == 0:
                raise NotConnectedError("the arm's control process was closed: call connect()")
            before = self.values[_SEQ]
            if before % 2 == 0:
                copy = self.values.copy()
                if self.values[_SEQ] == before:
                    return copy
            time.sleep(0)

    def close(self) -> None:
        self.values = np.zeros(0)
        self.shm.close()


# ---------------------------------------------------------------------------------------------- child
def _portable(exc: BaseException) -> BaseException:
    """`exc` if it survives pickling (the front's errors do), else a HalError with its message."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return HalError(f"{type(exc).__name__}: {exc}")


def _stats(arm: Arm) -> tuple[type[Counters], dict[str, int]] | None:
    """A CAN backend's counters as (their class, their values); None for other backends."""
    return (type(arm.stats), arm.stats.snapshot()) if isinstance(arm, BusDriver) else None


_CALLS: dict[str, Callable[..., Any]] = {
    "enable": Arm.enable,
    "disable": Arm.disable,
    "reset_fault": Arm.reset_fault,
    "stop": lambda arm, reason: arm.stop(reason),
    "fault": Arm.fault,
    "send_joint_delta": lambda arm, delta: arm.send_joint_delta(delta),
    "send_joint_positions": lambda arm, q: arm.send_joint_positions(q),
    "poll_settled": Arm.poll_settled,
    "fault_reason": lambda arm: arm.fault_reason,
    "stats": _stats,
    "tick_times": lambda arm: list(arm.tick_times_s) if isinstance(arm, BusDriver) else [],
}


class _Publisher:
    """Writes the child arm's state into the block; called by its control thread and after each command."""

    def __init__(self, arm: Arm, block: _StateBlock) -> None:
        self.arm, self.block = arm, block
        self._lock = threading.Lock()

    def publish(self) -> None:
        arm = self.arm
        with self._lock:  # read and written under one lock: a later snapshot is never overwritten by an older one
            try:
                state: ArmState | None = arm.read_state()
            except NotConnectedError:  # closed meanwhile: the status says so, the last state stays
                state = None
            self.block.write(arm.status, arm.is_moving, state, arm.goal_rad)


def _child_main(conn: Connection, shm_name: str, n_joints: int, build: Callable[[], Arm],
                realtime_priority: int | None) -> None:
    """The control process: build and connect the arm, publish its state, serve commands until `close`
    or until the parent goes away (then stop, brake, close)."""
    import gc

    block: _StateBlock | None = None
    try:
        # before any other thread starts: the arm's threads inherit it
        realtime = request_fifo(realtime_priority) if realtime_priority is not None else "normal"
        block = _StateBlock(SharedMemory(name=shm_name), n_joints)
        arm = build()
        arm.connect()
    except BaseException as exc:
        conn.send(("err", _portable(exc)))
        if block is not None:
            block.close()
        return
    publisher = _Publisher(arm, block)
    arm.observe_periods(publisher.publish)
    publisher.publish()
    gc.freeze()  # the start-up objects leave the collector's generations: shorter collections in the loop
    conn.send(("ok", realtime))
    closed = False
    try:
        while True:
            try:
                method, args = conn.recv()
            except (EOFError, OSError):
                break  # the parent is gone
            if method == "close":
                closed = True
                try:
                    arm.close()
                    reply: tuple[str, Any] = ("ok", None)
                except BaseException as exc:
                    reply = ("err", _portable(exc))
                publisher.publish()
                conn.send(reply)
                break
            try:
                reply = ("ok", _CALLS[method](arm, *args))
            except BaseException as exc:
                reply = ("err", _portable(exc))
            publisher.publish()
            conn.send(reply)
    finally:
        try:
            if not closed:
                _orphaned(arm)
        finally:
            block.close()


def _orphaned(arm: Arm) -> None:
    """The parent went away: stop the arm, let it brake to rest, close it."""
    arm.stop("control process: its parent went away")
    deadline = time.monotonic() + BRAKE_WAIT_S
    while arm.is_moving and time.monotonic() < deadline:
        time.sleep(0.01)
    arm.close()


# --------------------------------------------------------------------------------------------- parent
@dataclass(frozen=True)
class ProcessArmInfo:
    """What the child reported at start: its process id and the scheduling its threads got."""

    pid: int
    realtime: str


class ProcessArm(EnabledWhileInside):
    """The `hal.Arm` interface of an arm that `build()` makes and runs in a child process (module doc).

    description / config: the arm's model and front settings (the same the child's arm is built with:
    they answer `n_joints`, `config.dt_s`). build: a picklable callable returning a disconnected Arm (e.g.
    `functools.partial(CanArm, description, config, can_config)`). camera: the parent's camera.
    realtime_priority: SCHED_FIFO priority 1..99 for every thread of the child, or None.
    """

    def __init__(self, description: RobotDescription, config: ArmConfig, build: Callable[[], Arm],
                 camera: Camera | None = None, realtime_priority: int | None = None) -> None:
        if realtime_priority is not None and not 1 <= realtime_priority <= 99:
            raise HalError(f"realtime_priority must be in 1..99 (SCHED_FIFO) or None, got {realtime_priority}")
        self.description = description
        self.config = config
        self.camera = camera
        self._build = build
        self._realtime_priority = realtime_priority
        self._lock = threading.Lock()
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._block: _StateBlock | None = None
        self._lost: str | None = None  # why the child is gone, once it is
        self.info: ProcessArmInfo | None = None

    # ------------------------------------------------------------------ properties
    @property
    def n_joints(self) -> int:
        """Number of joints."""
        return self.description.n_joints

    @property
    def status(self) -> ArmStatus:
        """The child arm's status; FAULT once the child is gone; DISCONNECTED before connect / after close."""
        block = self._block  # once: a close() in another thread may clear it
        if block is None:
            return ArmStatus.DISCONNECTED
        if self._child_lost() is not None:
            return ArmStatus.FAULT
        try:
            return _STATUSES[int(block.read()[_STATUS])]
        except NotConnectedError:
            return ArmStatus.DISCONNECTED

    @property
    def fault_reason(self) -> str | None:
        """Why the arm is in FAULT (None otherwise)."""
        if self._block is None:
            return None
        lost = self._child_lost()
        return lost if lost is not None else self._call("fault_reason")

    @property
    def goal_rad(self) -> np.ndarray:
        """The current (clamped) joint goal [rad]."""
        values, n = self._values(), self.n_joints
        return values[_HEADER + 2 * n:].copy()

    @property
    def is_moving(self) -> bool:
        """True while the child's smoother is still streaming towards the goal (or braking)."""
        return bool(self._values()[_MOVING])

    @property
    def stats(self) -> Counters | None:
        """A snapshot of the child arm's counters (a CAN backend's stats class), or None."""
        answer = self._call("stats")
        if answer is None:
            return None
        cls, values = answer
        return cls(**values)

    def period_starts_s(self) -> list[float]:
        """When the child's control thread started each of its recent periods [s, its time.perf_counter()]
        (a CAN backend's `tick_times_s`; empty for others): the loop's timing, measured where it runs."""
        return self._call("tick_times")

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> ProcessArm:
        """Start the control process and connect its arm (INACTIVE), then open the camera. No-op when
        connected. Raises what building or connecting the arm raised in the child, HalError when the
        child does not come up within START_TIMEOUT_S."""
        with self._lock:
            if self._block is not None:
                return self
            shm = SharedMemory(create=True, size=_StateBlock.size(self.n_joints))
            block = _StateBlock(shm, self.n_joints)
            ctx = _context()
            parent_end, child_end = ctx.Pipe()
            process = ctx.Process(target=_child_main, name=f"arm-{self.description.name}", daemon=True,
                                  args=(child_end, shm.name, self.n_joints, self._build, self._realtime_priority))
            try:
                process.start()  # pickles the build: an unpicklable one raises here
                child_end.close()
                if not parent_end.poll(START_TIMEOUT_S):
                    raise HalError(f"the control process of arm '{self.description.name}' did not come up within "
                                   f"{START_TIMEOUT_S} s; check the bus (interface, channel) and try again")
                try:
                    kind, value = parent_end.recv()
                except EOFError:
                    process.join(timeout=5.0)
                    raise HalError(f"the control process of arm '{self.description.name}' ended while starting "
                                   f"(exit code {process.exitcode}); its output says why") from None
                if kind == "err":
                    raise value
            except BaseException:
                child_end.close()
                if process.pid is not None:
                    _end(process)
                parent_end.close()
                block.close()
                shm.unlink()
                raise
            self._process, self._conn, self._block, self._lost = process, parent_end, block, None
            self.info = ProcessArmInfo(pid=process.pid or -1, realtime=value)
            if value.startswith("refused"):
                log.warning("the control process of arm '%s': real-time priority %s %s; it runs with normal "
                            "scheduling (grant CAP_SYS_NICE or an rtprio limit, docs/can.md)", self.description.name,
                            self._realtime_priority, value)
        if self.camera is not None:
            try:
                self.camera.open()
            except BaseException:
                self.close()
                raise
        return self

    def close(self) -> None:
        """Close the child's arm, end the child, release the shared block and the camera. Idempotent."""
        with self._lock:
            if self._block is None:
                return
            if self._child_lost() is None:
                try:
                    self._call_locked("close")
                except HalError as exc:
                    log.warning("closing the control process of arm '%s': %s", self.description.name, exc)
            assert self._process is not None and self._conn is not None
            _end(self._process)
            self._conn.close()
            self._block.close()
            self._block.shm.unlink()
            self._block = None
        if self.camera is not None:
            self.camera.close()

    # ------------------------------------------------------------------ the Arm interface
    def enable(self) -> None:
        """As `hal.Arm.enable`, in the child."""
        self._call("enable")

    def disable(self) -> None:
        """As `hal.Arm.disable`, in the child."""
        self._call("disable")

    def reset_fault(self) -> None:
        """As `hal.Arm.reset_fault`, in the child."""
        self._call("reset_fault")

    def stop(self, reason: str = "stop() called") -> None:
        """As `hal.Arm.stop`, in the child. No-op when disconnected or when the child is gone (its arm
        was stopped by its own watchdogs or when it ended)."""
        if self._block is None or self._child_lost() is not None:
            return
        self._call("stop", reason)

    def fault(self, reason: str) -> None:
        """As `hal.Arm.fault`, in the child."""
        if self._block is None or self._child_lost() is not None:
            return
        self._call("fault", reason)

    def send_joint_delta(self, delta: np.ndarray) -> np.ndarray:
        """As `hal.Arm.send_joint_delta` (the front's checks run in the child and raise here)."""
        return self._call("send_joint_delta", np.asarray(delta))

    def send_joint_positions(self, positions: np.ndarray) -> np.ndarray:
        """As `hal.Arm.send_joint_positions`."""
        return self._call("send_joint_positions", np.asarray(positions))

    def read_state(self) -> ArmState:
        """The measured state the child published last (at most one control period old). Raises
        NotConnectedError, ArmFaultError when the child is gone."""
        values, n = self._values(), self.n_joints
        return ArmState(positions_rad=values[_HEADER:_HEADER + n].copy(),
                        velocities_rad_s=values[_HEADER + n:_HEADER + 2 * n].copy(), timestamp_s=float(values[_STAMP]))

    def settle(self, timeout_s: float = 5.0) -> ArmState:
        """As `hal.Arm.settle`: polls the child once a period (which feeds its command watchdog)."""
        deadline = time.monotonic() + timeout_s
        while True:
            state = self._call("poll_settled")
            if state is not None:
                return state
            if time.monotonic() >= deadline:
                raise SettleTimeoutError(settle_timeout_message(timeout_s, self.goal_rad, self.read_state()))
            time.sleep(self.config.dt_s)

    # ------------------------------------------------------------------ internals
    def _values(self) -> np.ndarray:
        block = self._block  # once: a close() in another thread may clear it (then read() raises)
        if block is None:
            raise NotConnectedError(f"arm '{self.description.name}' is not connected: call connect()")
        lost = self._child_lost()
        if lost is not None:
            raise ArmFaultError(lost)
        return block.read()

    def _child_lost(self) -> str | None:
        """Why the child is gone (None while it lives)."""
        if self._lost is None and self._process is not None and not self._process.is_alive():
            self._lost = (f"the control process of arm '{self.description.name}' ended (exit code "
                          f"{self._process.exitcode}); its arm stopped with it: connect() again")
        return self._lost

    def _call(self, method: str, *args: Any) -> Any:
        with self._lock:
            if self._block is None:
                raise NotConnectedError(f"{method}() needs a connected arm '{self.description.name}': call "
                                        "connect()")
            return self._call_locked(method, *args)

    def _call_locked(self, method: str, *args: Any) -> Any:
        lost = self._child_lost()
        if lost is not None:
            raise ArmFaultError(f"{method}() refused: {lost}")
        assert self._conn is not None
        try:
            self._conn.send((method, args))
            if not self._conn.poll(CALL_TIMEOUT_S):
                raise ArmFaultError(f"{method}(): the control process of arm '{self.description.name}' did not "
                                    f"answer within {CALL_TIMEOUT_S} s")
            kind, value = self._conn.recv()
        except (EOFError, OSError, BrokenPipeError) as exc:
            self._lost = f"the control process of arm '{self.description.name}' is gone ({exc!r})"
            raise ArmFaultError(f"{method}() refused: {self._lost}") from None
        if kind == "err":
            raise value
        return value


def _end(process: multiprocessing.process.BaseProcess) -> None:
    """Wait for the child to exit; terminate it if it does not within a few seconds."""
    process.join(timeout=5.0)
    if process.is_alive():
        process.terminate()
        process.join(timeout=2.0)
