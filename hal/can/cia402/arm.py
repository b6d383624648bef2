"""`Cia402Arm`: a hal.Arm whose joints are CiA 402 servo drives on CANopen (the `canopen` library).

Only the driver lives here; limits, clamping, ruckig smoothing, the command watchdog and the motion
monitor are the front's (hal.arm), shared with every other backend.

Bring-up (`connect()`), per drive, all through canopen (NMT, SDO, PDO objects of a `BaseNode402`):

1. NMT pre-operational; SDO checks: device type 0x1000 is CiA 402, the encoder resolution 0x608F matches
   the EDS (the units), mode of operation 0x6060 := 8 (cyclic synchronous position) confirmed by 0x6061.
2. SDO configuration: heartbeat producer 0x1017; PDO mapping: RPDO 1 = controlword 0x6040 + target
   position 0x607A, TPDO 1 = statusword 0x6041 + position actual 0x6064, TPDO 2 = velocity actual 0x606C
   (+ torque actual 0x6077), all synchronous (transmission type 1); the other PDOs are switched off.
3. NMT operational, confirmed by the drive's heartbeat; the control thread starts and the first TPDOs arrive.

Control thread, every period at `ArmConfig.control_rate_hz`: the checks (a pending fault from an EMCY or a
drive fault, the heartbeat consumer, the TPDO watchdog, a drive that left operation enabled), then the
front's `control_step()` while ACTIVE or braking (the setpoint goes into each RPDO 1), else the
`stop_mode` controlword; then one RPDO 1 per drive and one SYNC: each drive applies its RPDO at the SYNC
and answers with its TPDOs. A lost heartbeat or a fault sends the stop cycle (RPDOs + SYNC) at once.

`enable()` walks each drive's CiA 402 state machine (canopen's State402 table: switch on disabled ->
ready to switch on -> switched on -> operation enabled; fault -> fault reset) with SYNC cycles of its own,
the target held at the measured position. A drive that stays in FAULT raises DriveFaultError.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError
from canopen.pdo.base import PDO_NOT_VALID
from canopen.profiles.p402 import BaseNode402, State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hal.arm import Arm, ArmConfig
from hal.camera import Camera
from hal.can.bus import open_bus
from hal.can.bus_driver import BusDriver
from hal.can.cia402.drive import CIA402_PROFILE, CSP_MODE, DriveDictionary, load_drive_dictionary
from hal.can.cia402.errors import DriveFaultError, DriveStateError, EdsError, SdoAbortError
from hal.can.cia402.joint_map import Cia402JointMap
from hal.can.counters import Counters
from hal.can.errors import CanBusError, CanConfigError, MotorNotAnsweringError
from hal.monitor import Tracking
from hal.types import ArmState, ArmStatus
from robots.description import RobotDescription

log = logging.getLogger(__name__)

# controlwords (CiA 402)
CW_DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE
CW_QUICK_STOP = State402.CW_QUICK_STOP
CW_ENABLE_OPERATION = State402.CW_OPERATION_ENABLED
CW_FAULT_RESET = State402.CW_SWITCH_ON_DISABLED  # bit 7: a rising edge resets a fault
SW_FAULT = 0x0008
OPERATION_ENABLED = "OPERATION ENABLED"
NMT_OPERATIONAL = 5
NMT_STATE_NAMES = canopen.nmt.NMT_STATES
STOP_MODES = ("disable", "quick_stop", "hold")
_JOIN_TIMEOUT_S = 2.0
_NOTIFIER_CYCLE_S = 0.05  # the receive thread's poll: bounds how long close() waits for it
_SEND_FAILURES_IN_A_ROW = 5


@dataclass(frozen=True)
class Cia402ArmConfig:
    """How a Cia402Arm talks to its drives.

    interface / channel / bitrate: the python-can bus (None: python-can's configuration).
    joint_map: a Cia402JointMap, its file, or None for `Cia402JointMap.default_for(description)`.
    eds: the drives' EDS (None: the joint map's, else the shipped mock drive's).
    heartbeat_period_s: written to each drive's producer heartbeat time 0x1017 [s].
    heartbeat_timeout_s: heartbeat consumer time: a drive silent this long faults and stops the arm [s].
    feedback_timeout_s: a drive whose TPDOs stop this long faults the arm [s].
    sdo_timeout_s: one SDO response [s]. sdo_attempts: requests per SDO transfer before a drive counts as not
        answering (canopen's MAX_RETRIES: a frame lost on the bus is sent again).
    connect_timeout_s: NMT state changes and first feedback [s].
    enable_timeout_s: the CiA 402 state machine's walk to operation enabled [s].
    stop_mode: "disable" (controlword disable voltage: power stage off), "quick_stop" (the drive's quick
        stop) or "hold" (stay in operation enabled, the target held at the pose where the stop found it).
    tracking_lag_s: how long the drives may trail a setpoint (SYNC pipeline + position loop) [s].
    freeze_heap: at connect, freeze the heap (`hal.realtime.freeze_heap`), so the garbage collector's full
        collections do not stall the control thread; False leaves the collector as it is.
    """

    interface: str | None = None
    channel: str | int | None = None
    bitrate: int | None = None
    joint_map: Cia402JointMap | str | Path | None = None
    eds: str | Path | None = None
    heartbeat_period_s: float = 0.02
    heartbeat_timeout_s: float = 0.1
    feedback_timeout_s: float = 0.1
    sdo_timeout_s: float = 0.3
    sdo_attempts: int = 2
    connect_timeout_s: float = 1.0
    enable_timeout_s: float = 0.5
    stop_mode: str = "disable"
    tracking_lag_s: float = 0.05
    freeze_heap: bool = True

    def __post_init__(self) -> None:
        if self.stop_mode not in STOP_MODES:
            raise CanConfigError(f"stop_mode '{self.stop_mode}' is not valid; choose one of {list(STOP_MODES)}")
        for name in ("heartbeat_period_s", "heartbeat_timeout_s", "feedback_timeout_s", "sdo_timeout_s",
                     "connect_timeout_s", "enable_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise CanConfigError(f"{name} must be a positive number of seconds, got {value!r}")
        if isinstance(self.sdo_attempts, bool) or not isinstance(self.sdo_attempts, int) or self.sdo_attempts < 1:
            raise CanConfigError(f"sdo_attempts must be a whole number of at least 1, got {self.sdo_attempts!r}")
        if not 0.001 <= self.heartbeat_period_s <= 65.535:
            raise CanConfigError(f"heartbeat_period_s must be in 0.001..65.535 s (0x1017 is in ms), got "
                                 f"{self.heartbeat_period_s}")
        if self.heartbeat_timeout_s <= self.heartbeat_period_s:
            raise CanConfigError(f"heartbeat_timeout_s ({self.heartbeat_timeout_s} s) must exceed heartbeat_period_s "
                                 f"({self.heartbeat_period_s} s): the consumer must allow for one beat")
        if not (math.isfinite(self.tracking_lag_s) and self.tracking_lag_s >= 0):
            raise CanConfigError(f"tracking_lag_s must be a non-negative number of seconds, got {self.tracking_lag_s}")
        if not isinstance(self.freeze_heap, bool):
            raise CanConfigError(f"freeze_heap must be True or False, got {self.freeze_heap!r}")


@dataclass
class Cia402ArmStats(Counters):
    """Counters of the CiA 402 backend (they only grow)."""

    syncs_sent: int = 0
    commands_sent: int = 0  # RPDOs carrying a setpoint of the front
    stop_frames_sent: int = 0  # RPDOs carrying the stop_mode controlword
    tpdos_received: int = 0
    heartbeats_received: int = 0
    emcy_received: int = 0
    send_failures: int = 0
    overruns: int = 0


@dataclass
class _Measured:
    """Per-drive feedback (guarded by Cia402Arm._state_lock); counts as the drive reports them."""

    n: int
    position: np.ndarray = field(init=False)  # counts
    velocity: np.ndarray = field(init=False)  # counts/s
    torque: np.ndarray = field(init=False)  # per mille of rated torque
    statusword: np.ndarray = field(init=False)
    bus_ts: np.ndarray = field(init=False)  # bus timestamp of the last TPDO 1 [s, time.time()]
    fresh_s: np.ndarray = field(init=False)  # monotonic time of the last TPDO 1
    tpdo1_count: np.ndarray = field(init=False)
    heartbeat_s: np.ndarray = field(init=False)  # monotonic time of the last heartbeat
    nmt_state: np.ndarray = field(init=False)  # NMT state the last heartbeat reported (-1: none yet)

    def __post_init__(self) -> None:
        n = self.n
        self.position, self.velocity, self.torque = np.zeros(n), np.zeros(n), np.zeros(n)
        self.statusword = np.zeros(n, dtype=np.int64)
        self.bus_ts, self.fresh_s, self.heartbeat_s = np.full(n, -np.inf), np.full(n, -np.inf), np.full(n, -np.inf)
        self.tpdo1_count = np.zeros(n, dtype=np.int64)
        self.nmt_state = np.full(n, -1, dtype=np.int64)


def _resolve_joint_map(source: Cia402JointMap | str | Path | None, description: RobotDescription) -> Cia402JointMap:
    if source is None:
        return Cia402JointMap.default_for(description)
    return source if isinstance(source, Cia402JointMap) else Cia402JointMap.load(source)


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword reports (canopen's State402 masks), 'UNKNOWN' for none."""
    for state, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    return "UNKNOWN"


def next_controlword(state: str, target: str = OPERATION_ENABLED) -> int | None:
    """The controlword of the next transition from `state` towards `target` (canopen's State402 table)."""
    step = target if (state, target) in State402.TRANSITIONTABLE else State402.next_state_indirect(state)
    return State402.TRANSITIONTABLE.get((state, step))


class Cia402Arm(BusDriver, Arm):
    """An arm whose joints are CiA 402 servo drives in cyclic synchronous position mode on a CANopen bus."""

    def __init__(self, description: RobotDescription, config: ArmConfig | None = None,
                 cia402_config: Cia402ArmConfig | None = None, camera: Camera | None = None) -> None:
        self.can_config = cia402_config or Cia402ArmConfig()
        if config is not None and config.motion != "smooth":
            raise CanConfigError(f"a CAN arm moves only with motion='smooth' (ruckig), got {config.motion!r}")
        self.joint_map = _resolve_joint_map(self.can_config.joint_map, description)
        self.dictionary: DriveDictionary = load_drive_dictionary(self.can_config.eds or self.joint_map.eds)
        self.units = self.dictionary.units
        self.joint_map.check_fits(description, self.units.position_range_rad)
        self.stats = Cia402ArmStats()
        self.tick_times_s: collections.deque[float] = collections.deque(maxlen=200_000)  # period starts [s]
        self._network: canopen.Network | None = None
        self._nodes: list[BaseNode402] = []
        self._measured = _Measured(self.joint_map.n_joints)
        self._state_lock = threading.Lock()
        self._feedback = threading.Condition(self._state_lock)
        self._fault_lock = threading.Lock()
        self._pending_fault: str | None = None
        self._last_emcy: list[str | None] = [None] * self.joint_map.n_joints
        self._controlword = np.full(self.joint_map.n_joints, CW_DISABLE_VOLTAGE, dtype=np.int64)
        self._target = np.zeros(self.joint_map.n_joints, dtype=np.int64)
        self._hold_counts: np.ndarray | None = None
        self._enable_grace_until_s = 0.0
        self._cycled = False
        self._configured = False
        self._send_failure_run = 0
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        super().__init__(description, config, camera)
        self._period_s = 1.0 / self.config.control_rate_hz

    # ------------------------------------------------------------------ public extras
    @property
    def network(self) -> canopen.Network | None:
        """The canopen network (None while disconnected)."""
        return self._network

    def node(self, joint: int) -> BaseNode402:
        """The canopen node of joint index `joint` (while connected)."""
        return self._nodes[joint]

    def read_sdo(self, joint: int, index: int, subindex: int = 0) -> bytes:
        """Upload object index:subindex from the drive of joint `joint` (raw bytes).

        Raises SdoAbortError (code and meaning) when the drive aborts, MotorNotAnsweringError without an answer.
        """
        node = self._nodes[joint]
        with self._sdo_errors(joint, index, subindex, "upload"):
            return node.sdo.upload(index, subindex)

    # ------------------------------------------------------------------ connect / close
    def _driver_connect(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            raise CanBusError("cannot connect: the control thread of the previous connection is still running")
        cfg = self.can_config
        bus = open_bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
        network = canopen.Network(bus)
        network.NOTIFIER_CYCLE = _NOTIFIER_CYCLE_S
        network.connect()
        self._network = network
        self._measured = _Measured(self.joint_map.n_joints)
        self._pending_fault = None
        self._last_emcy = [None] * self.joint_map.n_joints
        self._hold_counts = None
        self._send_failure_run = 0
        self._controlword[:] = CW_DISABLE_VOLTAGE
        self._configured = False  # every drive's PDOs mapped: cycles can be sent
        try:
            self._nodes = [self._add_node(network, i, jm.node_id) for i, jm in enumerate(self.joint_map.joints)]
            for node in self._nodes:
                node.nmt.state = "PRE-OPERATIONAL"
            for i, node in enumerate(self._nodes):
                self._configure(i, node)
            self._configured = True
            for node in self._nodes:
                node.nmt.state = "OPERATIONAL"
            self._wait_operational(cfg.connect_timeout_s)
            self._stopping = stopping = threading.Event()
            if cfg.freeze_heap:
                self._hold_frozen_heap()
            self._thread = threading.Thread(target=self._control_loop, args=(stopping,), name="cia402-control",
                                            daemon=True)
            self._thread.start()
            self._wait_first_feedback(cfg.connect_timeout_s)
        except BaseException:
            self._shutdown()
            raise

    def _add_node(self, network: canopen.Network, joint: int, node_id: int) -> BaseNode402:
        node = BaseNode402(node_id, self.dictionary.object_dictionary(node_id))
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = self.can_config.sdo_timeout_s
        node.sdo.MAX_RETRIES = self.can_config.sdo_attempts  # canopen counts the first request
        node.emcy.add_callback(functools.partial(self._on_emcy, joint))
        network.subscribe(0x700 + node_id, functools.partial(self._on_heartbeat, joint))
        return node

    def _configure(self, joint: int, node: BaseNode402) -> None:
        """SDO checks and configuration of one drive (pre-operational). Raises EdsError, SdoAbortError,
        DriveStateError, MotorNotAnsweringError naming the node and the object."""
        jm = self.joint_map.joints[joint]
        label = f"node {jm.node_id} (joint '{jm.joint}')"
        device_type = self._sdo_read(joint, 0x1000)
        if device_type & 0xFFFF != CIA402_PROFILE:
            raise DriveStateError(f"{label}: device type 0x1000 = 0x{device_type:08X} is not a CiA 402 drive; check "
                                  "the node id in the joint map")
        od = node.object_dictionary
        for sub in (1, 2):
            expected = od[0x608F][sub].default
            actual = self._sdo_read(joint, 0x608F, sub)
            if actual != expected:
                raise EdsError(f"{label}: the drive's position encoder resolution 0x608F:{sub} = {actual} differs from "
                               f"the EDS '{self.dictionary.path}' ({expected}): the units would be wrong; use the "
                               "drive's own EDS/DCF or set 0x608F on the drive")
        self._sdo_write(joint, 0x1017, max(1, round(self.can_config.heartbeat_period_s * 1000)))
        self._sdo_write(joint, 0x6060, CSP_MODE)
        mode = self._sdo_read(joint, 0x6061)
        if mode != CSP_MODE:
            raise DriveStateError(f"{label} did not take cyclic synchronous position mode: 0x6060 := {CSP_MODE}, but "
                                  f"0x6061 (mode display) reports {mode}; check its supported modes 0x6502")
        self._target[joint] = self._sdo_read(joint, 0x6064)  # the first RPDO holds the drive where it is
        layout = {("rpdo", 1): [0x6040, 0x607A], ("tpdo", 1): [0x6041, 0x6064],
                  ("tpdo", 2): [0x606C] + ([0x6077] if self.dictionary.has_torque else [])}
        for kind in ("rpdo", "tpdo"):
            maps = getattr(node, kind)
            for number, pdo_map in maps.map.items():
                com_index = pdo_map.com_record.od.index
                with self._sdo_errors(joint, com_index, 1, "download"):
                    objects = layout.get((kind, number))
                    if objects is None:  # a PDO this backend does not use: switched off
                        if pdo_map.predefined_cob_id is not None:
                            pdo_map.com_record[1].raw = pdo_map.predefined_cob_id | PDO_NOT_VALID
                        continue
                    pdo_map.clear()
                    for index in objects:
                        pdo_map.add_variable(index)
                    pdo_map.cob_id = pdo_map.predefined_cob_id
                    pdo_map.trans_type = 1
                    pdo_map.enabled = True
                    pdo_map.save()
        node.setup_pdos(upload=False)  # BaseNode402 caches the statusword of TPDO 1
        node.tpdo[1].add_callback(functools.partial(self._on_tpdo1, joint))
        node.tpdo[2].add_callback(functools.partial(self._on_tpdo2, joint))
        node.controlword = CW_DISABLE_VOLTAGE
        node.rpdo_pointers[0x607A].raw = int(self._target[joint])

    def _sdo_read(self, joint: int, index: int, subindex: int | None = None) -> int:
        node = self._nodes[joint]
        with self._sdo_errors(joint, index, subindex or 0, "upload"):
            obj = node.sdo[index] if subindex is None else node.sdo[index][subindex]
            return int(obj.raw)

    def _sdo_write(self, joint: int, index: int, value: int) -> None:
        with self._sdo_errors(joint, index, 0, "download"):
            self._nodes[joint].sdo[index].raw = value

    @contextlib.contextmanager
    def _sdo_errors(self, joint: int, index: int, subindex: int, action: str) -> Iterator[None]:
        """canopen's SDO errors as HAL errors naming the node, joint, object and what to do."""
        jm = self.joint_map.joints[joint]
        od = self._nodes[joint].object_dictionary if joint < len(self._nodes) else {}
        name = od[index].name if index in od else "not in the EDS"
        where = f"0x{index:04X}:{subindex:02X} ({name})"
        try:
            yield
        except SdoAbortedError as exc:
            meaning = SdoAbortedError.CODES.get(exc.code, "unknown abort code")
            hint = ("the drive lacks this object: check that the EDS matches the drive and its firmware"
                    if exc.code in (0x06020000, 0x06090011) else "check the value against the drive's manual")
            raise SdoAbortError(f"node {jm.node_id} (joint '{jm.joint}') aborted the SDO {action} of {where} with "
                                f"code 0x{exc.code:08X}: {meaning}; {hint}", jm.node_id, index, subindex, exc.code,
                                meaning) from None
        except SdoCommunicationError as exc:
            cfg = self.can_config
            raise MotorNotAnsweringError(
                f"node {jm.node_id} (joint '{jm.joint}') did not answer the SDO {action} of {where} in "
                f"{cfg.sdo_attempts} request(s) of {cfg.sdo_timeout_s} s each on {cfg.interface}:{cfg.channel} "
                f"({exc}); check power, wiring, bitrate and the node id in the joint map") from None

    def _wait_operational(self, timeout_s: float) -> None:
        """Wait until every drive's heartbeat reports NMT OPERATIONAL; raise naming the ones that do not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._state_lock:
                if np.all(self._measured.nmt_state == NMT_OPERATIONAL):
                    return
            time.sleep(0.002)
        with self._state_lock:
            states = self._measured.nmt_state.copy()
        silent = [j for j, s in zip(self.joint_map.joints, states, strict=True) if s < 0]
        if silent:
            raise MotorNotAnsweringError(
                f"no heartbeat from node(s) {[j.node_id for j in silent]} within {timeout_s} s after writing their "
                "producer heartbeat time 0x1017; check the drives and their node ids")
        stuck = [f"node {j.node_id} (joint '{j.joint}') in {NMT_STATE_NAMES.get(int(s), s)}"
                 for j, s in zip(self.joint_map.joints, states, strict=True) if s != NMT_OPERATIONAL]
        raise DriveStateError(f"{', '.join(stuck)}: never left for OPERATIONAL within {timeout_s} s of the NMT start "
                              "command; read the drive's error register 0x1001 and error code 0x603F (a drive "
                              "refuses OPERATIONAL on a configuration error) and check its manual")

    def _wait_first_feedback(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._feedback:
            while not np.all(np.isfinite(self._measured.fresh_s)):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._feedback.wait(left)
            missing = [j.node_id for j, f in zip(self.joint_map.joints, self._measured.fresh_s, strict=True)
                       if not np.isfinite(f)]
        if missing:
            raise MotorNotAnsweringError(f"node(s) {missing} sent no TPDO within {timeout_s} s of the first SYNCs; "
                                         "check their PDO configuration and the SYNC COB-ID 0x1005")

    def _driver_close(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        """Stop the control thread, switch the drives off (disable voltage, NMT pre-operational), close the bus."""
        self._stopping.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=_JOIN_TIMEOUT_S)
            if self._thread.is_alive():
                log.warning("CiA 402 control thread did not stop within %s s", _JOIN_TIMEOUT_S)
        self._release_heap()
        network, self._network = self._network, None
        if network is None:
            return
        try:
            if self._configured:
                self._controlword[:] = CW_DISABLE_VOLTAGE
                self._cycle(network, "stop_frames_sent")
            for node in self._nodes:
                with contextlib.suppress(Exception):
                    node.nmt.state = "PRE-OPERATIONAL"
        finally:
            self._nodes, self._configured = [], False
            with contextlib.suppress(Exception):
                network.disconnect()

    # ------------------------------------------------------------------ enable / disable / stop
    def _driver_enable(self) -> None:
        """Walk every drive to operation enabled (fault reset where needed), the target at its measured pose.

        Raises MotorNotAnsweringError (stale heartbeat or feedback), DriveFaultError (a fault the reset does
        not clear), DriveStateError (no operation enabled within enable_timeout_s); the drives are then
        switched off again.
        """
        reason = self._supervision_reason()
        if reason is not None:
            raise MotorNotAnsweringError(f"cannot enable: {reason}")
        self._hold_counts = None
        deadline = time.monotonic() + self.can_config.enable_timeout_s
        try:
            while True:
                with self._state_lock:
                    statuswords = self._measured.statusword.copy()
                    self._target[:] = self._measured.position.astype(np.int64)
                states = [state_of(int(s)) for s in statuswords]
                if all(s == OPERATION_ENABLED for s in states):
                    break
                if time.monotonic() > deadline:
                    self._raise_not_enabled(states, statuswords)
                for i, state in enumerate(states):
                    if state == "FAULT" and self._controlword[i] & CW_FAULT_RESET:
                        self._controlword[i] = CW_DISABLE_VOLTAGE  # bit 7 low first: the next reset is an edge
                    elif state != OPERATION_ENABLED:
                        cw = next_controlword(state)
                        self._controlword[i] = CW_DISABLE_VOLTAGE if cw is None else cw
                self._sync_and_wait()
        except BaseException:
            self._controlword[:] = CW_DISABLE_VOLTAGE
            self._sync_and_wait()
            raise
        self._controlword[:] = CW_ENABLE_OPERATION
        self._enable_grace_until_s = time.monotonic() + max(2 * self._period_s, self.can_config.feedback_timeout_s)

    def _raise_not_enabled(self, states: list[str], statuswords: np.ndarray) -> None:
        faulted = [i for i, s in enumerate(states) if s == "FAULT"]
        if faulted:
            parts = []
            for i in faulted:
                jm = self.joint_map.joints[i]
                code = self._sdo_read(i, 0x603F) if 0x603F in self._nodes[i].object_dictionary else None
                emcy = self._last_emcy[i] or "no EMCY received"
                parts.append(f"node {jm.node_id} (joint '{jm.joint}') error code 0x603F = "
                             f"{'n/a' if code is None else f'0x{code:04X}'} (last EMCY: {emcy})")
            raise DriveFaultError(f"cannot enable: {'; '.join(parts)}: the fault reset did not clear it; remove the "
                                  "cause (see the drive's manual for the code), then enable() again")
        stuck = [f"node {j.node_id} (joint '{j.joint}') in {s} (statusword 0x{int(w):04X})"
                 for j, s, w in zip(self.joint_map.joints, states, statuswords, strict=True) if s != OPERATION_ENABLED]
        raise DriveStateError(f"cannot enable: {', '.join(stuck)} did not reach OPERATION ENABLED within "
                              f"{self.can_config.enable_timeout_s} s; check the drive's power stage supply and manual")

    def _sync_and_wait(self) -> None:
        """One cycle from the caller's thread; wait (up to a few periods) for every drive's TPDO 1 of it."""
        network = self._network
        if network is None:
            return
        with self._state_lock:
            before = self._measured.tpdo1_count.copy()
        self._cycle(network, "stop_frames_sent")
        deadline = time.monotonic() + max(10 * self._period_s, 0.05)
        with self._feedback:
            while np.any(self._measured.tpdo1_count <= before):
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._feedback.wait(left)

    def _driver_disable(self) -> None:
        self._apply_stop()
        self._cycle_now()

    def _driver_stop(self) -> None:
        self._apply_stop()
        self._cycle_now()

    def _apply_stop(self) -> None:
        """The stop_mode's controlword and target for every drive."""
        with self._state_lock:
            measured = self._measured.position.astype(np.int64)
            statuswords = self._measured.statusword.copy()
        mode = self.can_config.stop_mode
        if mode == "hold":
            if self._hold_counts is None:
                self._hold_counts = measured
            enabled = np.array([state_of(int(s)) == OPERATION_ENABLED for s in statuswords])
            self._target[:] = np.where(enabled, self._hold_counts, measured)
            self._controlword[:] = np.where(enabled, CW_ENABLE_OPERATION, CW_DISABLE_VOLTAGE)
            return
        self._target[:] = measured
        self._controlword[:] = CW_QUICK_STOP if mode == "quick_stop" else CW_DISABLE_VOLTAGE

    def _cycle_now(self) -> None:
        if self._network is not None:
            self._cycle(self._network, "stop_frames_sent")

    # ------------------------------------------------------------------ setpoints and feedback
    def _driver_write(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        motor, _ = self.joint_map.to_motor(positions_rad, velocities_rad_s)
        self._target[:] = self.units.to_counts(motor)
        self._controlword[:] = CW_ENABLE_OPERATION
        self._hold_counts = None

    def _driver_read(self) -> ArmState:
        with self._state_lock:
            counts, rate = self._measured.position.copy(), self._measured.velocity.copy()
            stamp = float(self._measured.fresh_s.min())
        q, qd = self.joint_map.to_joint(counts / self.units.counts_per_rad, rate / self.units.counts_per_rad)
        return ArmState(positions_rad=q, velocities_rad_s=qd, timestamp_s=stamp)

    def _driver_tracking(self) -> Tracking:
        cfg = self.can_config
        return Tracking(lag_s=cfg.tracking_lag_s, max_sample_age_s=2 * cfg.feedback_timeout_s)

    def motor_torques_nm(self) -> np.ndarray:
        """Last reported torque actual values 0x6077 [N·m, motor side] (0 without a rated torque)."""
        with self._state_lock:
            return np.array([self.units.torque_nm(t) for t in self._measured.torque])

    def _on_tpdo1(self, joint: int, pdo_map) -> None:
        statusword, position = int(pdo_map.map[0].raw), int(pdo_map.map[1].raw)
        stamp = pdo_map.timestamp if pdo_map.timestamp else time.time()
        with self._feedback:
            m = self._measured
            was_faulted = bool(m.statusword[joint] & SW_FAULT)
            m.statusword[joint], m.position[joint] = statusword, position
            m.bus_ts[joint], m.fresh_s[joint] = stamp, time.monotonic()
            m.tpdo1_count[joint] += 1
            self._feedback.notify_all()
        self.stats.count("tpdos_received")
        if statusword & SW_FAULT and not was_faulted:
            jm = self.joint_map.joints[joint]
            self._request_fault(f"node {jm.node_id} (joint '{jm.joint}') reports FAULT (statusword "
                                f"0x{statusword:04X}; last EMCY: {self._last_emcy[joint] or 'none'}); remove the "
                                "cause, then reset_fault() and enable() (which resets the drive's fault)")

    def _on_tpdo2(self, joint: int, pdo_map) -> None:
        velocity = int(pdo_map.map[0].raw)
        torque = int(pdo_map.map[1].raw) if len(pdo_map.map) > 1 else 0
        with self._state_lock:
            self._measured.velocity[joint], self._measured.torque[joint] = velocity, torque
        self.stats.count("tpdos_received")

    def _on_heartbeat(self, joint: int, can_id: int, data: bytes, timestamp: float) -> None:
        if not data:
            return
        with self._state_lock:
            self._measured.heartbeat_s[joint] = time.monotonic()
            self._measured.nmt_state[joint] = data[0] & 0x7F
        self.stats.count("heartbeats_received")

    def _on_emcy(self, joint: int, emcy: EmcyError) -> None:
        self.stats.count("emcy_received")
        if emcy.code & 0xFF00 == 0:  # "error reset / no error": the drive cleared its fault
            return
        jm = self.joint_map.joints[joint]
        text = f"EMCY 0x{emcy.code:04X} ({emcy.get_desc()}, error register 0x{emcy.register:02X})"
        self._last_emcy[joint] = text
        self._request_fault(f"node {jm.node_id} (joint '{jm.joint}') sent {text}; remove the cause, then "
                            "reset_fault() and enable() (which resets the drive's fault)")

    # ------------------------------------------------------------------ supervision
    def _watch_armed(self) -> bool:
        """Supervision runs while connected, except in a FAULT raised by fault() (its stop is sent)."""
        return self.status is not ArmStatus.DISCONNECTED and not (self.status is ArmStatus.FAULT
                                                                   and not self._stopped)

    def _supervision_reason(self) -> str | None:
        """Heartbeat consumer, NMT state, TPDO watchdog and (while ACTIVE) the CiA 402 state: a fault reason."""
        cfg = self.can_config
        now = time.monotonic()
        with self._state_lock:
            m = self._measured
            heartbeat_age, feedback_age = now - m.heartbeat_s, now - m.fresh_s
            nmt, statuswords = m.nmt_state.copy(), m.statusword.copy()
        joints = self.joint_map.joints
        lost = [j.node_id for j, a in zip(joints, heartbeat_age, strict=True) if a > cfg.heartbeat_timeout_s]
        if lost:
            return (f"heartbeat consumer: no heartbeat from node(s) {lost} for more than {cfg.heartbeat_timeout_s} s; "
                    "check the drives' power and the bus, then reset_fault()")
        left = [f"node {j.node_id} in NMT {NMT_STATE_NAMES.get(int(s), s)}"
                for j, s in zip(joints, nmt, strict=True) if s != NMT_OPERATIONAL]
        if left:
            return f"{', '.join(left)} (not OPERATIONAL: no PDOs); check the drive, then reset_fault()"
        silent = [j.node_id for j, a in zip(joints, feedback_age, strict=True) if a > cfg.feedback_timeout_s]
        if silent:
            return (f"feedback watchdog: no TPDO from node(s) {silent} for more than {cfg.feedback_timeout_s} s; "
                    "check the bus and the drives, then reset_fault()")
        if self.status is ArmStatus.ACTIVE and time.monotonic() > self._enable_grace_until_s:
            off = [f"node {j.node_id} (joint '{j.joint}') is in {state_of(int(s))} (statusword 0x{int(s):04X})"
                   for j, s in zip(joints, statuswords, strict=True) if state_of(int(s)) != OPERATION_ENABLED]
            if off:
                return f"{', '.join(off)}, no longer OPERATION ENABLED; check the drive, then reset_fault()"
        return None

    def _fault_if(self, reason: str | None) -> bool:
        if reason is None or not self._watch_armed():
            return False
        self.fault(reason)  # the front calls _driver_stop(): the stop cycle leaves now
        return True

    # ------------------------------------------------------------------ the cycle
    def _cycle(self, network: canopen.Network, counter: str) -> None:
        """One RPDO 1 per drive (controlword, target) and one SYNC; send failures are counted (never raises)."""
        failed = False
        for node, cw, target in zip(self._nodes, self._controlword, self._target, strict=True):
            try:
                node.controlword = int(cw)
                node.rpdo_pointers[0x607A].raw = int(target)
                node.rpdo[1].transmit()
                self.stats.count(counter)
            except (can.CanError, OSError, RuntimeError) as exc:
                self.stats.count("send_failures")
                failed = True
                log.warning("RPDO to node %d not sent: %s", node.id, exc)
        try:
            network.sync.transmit()
            self.stats.count("syncs_sent")
        except (can.CanError, OSError, RuntimeError) as exc:
            self.stats.count("send_failures")
            failed = True
            log.warning("SYNC not sent: %s", exc)
        self._send_failure_run = self._send_failure_run + 1 if failed else 0
        if self._send_failure_run >= _SEND_FAILURES_IN_A_ROW:
            self._request_fault(f"{self._send_failure_run} cycles in a row failed to send; the bus may be off or its "
                                "buffer full: check the wiring and the interface, then reset_fault()")
        self._cycled = True

    def _tick(self, network: canopen.Network) -> None:
        with self._lock:
            self._cycled = False
            if self._fault_if(self._take_pending_fault() or (self._supervision_reason() if self._watch_armed()
                                                              else None)):
                return
            braking = self.status is ArmStatus.FAULT and self._stopped and self.is_moving
            if self.status is ArmStatus.ACTIVE or braking:
                self._control_step(monitor=True)  # the period observers run after _tick
            elif self.status is not ArmStatus.DISCONNECTED:
                self._apply_stop()
            else:  # connecting or closing: SYNCs for the first feedback, the drives switched off
                self._controlword[:] = CW_DISABLE_VOLTAGE
            if not self._cycled:
                counter = "commands_sent" if self.status is ArmStatus.ACTIVE or braking else "stop_frames_sent"
                self._cycle(network, counter)

    def _control_loop(self, stopping: threading.Event) -> None:
        network = self._network
        assert network is not None
        deadline = time.perf_counter()
        while not stopping.is_set():
            self.tick_times_s.append(time.perf_counter())
            try:
                self._tick(network)
            except Exception as exc:  # the loop must survive anything a period throws
                log.exception("CiA 402 control period failed")
                self._request_fault(f"control loop error: {exc!r}")
            self._period_done()
            deadline = self._next_deadline(deadline)
            stopping.wait(max(0.0, deadline - time.perf_counter()))

