"""Simulated CiA 402 servo drives: `canopen` LocalNodes on a python-can bus, loaded from the shipped EDS.

- `MockCia402Drive`: one drive. canopen gives it its SDO server, NMT slave (heartbeat producer), PDO
  maps and EMCY producer; this module adds what a servo drive does: the CiA 402 state machine driven by
  the controlword, the statusword bits, cyclic synchronous position following (applied at each SYNC,
  clamped to the software position limits 0x607D and the max profile velocity 0x607F, following error
  0x6065/0x6066 -> fault), and faults on demand (an EMCY, the fault bit, 0x603F), silence (no heartbeat, no
  PDOs, no SDO answers) and a node that refuses to leave pre-operational.
- `MockCia402Arm`: one drive per joint of a RobotDescription behind an optional plant whose camera renders
  the drives' actual positions, as hal.can.mock.MockArm does for MIT motors.
- `MockCia402CanArm`: a Cia402Arm with its own MockCia402Arm on a private virtual channel.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from hal.arm import ArmConfig
from hal.camera import SimCamera
from hal.can.bus import open_bus
from hal.can.cia402.arm import Cia402Arm, Cia402ArmConfig
from hal.can.cia402.drive import CSP_MODE, DriveDictionary, load_drive_dictionary
from hal.can.cia402.joint_map import Cia402JointMap
from hal.can.mock import unique_channel
from hal.can.mock_base import MockOwner, Plant, PlantMock
from robots.description import RobotDescription

Clock = Callable[[], float]

# statusword bits (CiA 402)
SW_VOLTAGE_ENABLED = 1 << 4
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12  # CSP: the drive follows the target position
SW_FOLLOWING_ERROR = 1 << 13
STATE_BITS = {
    "SWITCH ON DISABLED": 0x40 | 0x20, "READY TO SWITCH ON": 0x21 | SW_VOLTAGE_ENABLED,
    "SWITCHED ON": 0x23 | SW_VOLTAGE_ENABLED, "OPERATION ENABLED": 0x27 | SW_VOLTAGE_ENABLED,
    "QUICK STOP ACTIVE": 0x07 | SW_VOLTAGE_ENABLED, "FAULT": 0x08,
}
FOLLOWING_ERROR_CODE = 0x8611
OVER_TEMPERATURE_CODE = 0x4310  # CiA 301 / 402: excess temperature drive
_NMT_OPERATIONAL = 5
MOCK_SDO_TIMEOUT_S = 1.0
"""The simulated drives answer SDO from a Python thread that shares the CPU (and the GIL, in process) with the
arm, the plant and the renderer; on a loaded machine that thread can wait longer than a real drive's 0.3 s, so an
arm of mock drives waits this long for each SDO response [s]."""


def _command(controlword: int) -> str:
    """The device-control command a controlword gives (CiA 402), fault reset aside."""
    if not controlword & 0x02:
        return "disable voltage"
    if not controlword & 0x04:
        return "quick stop"
    if not controlword & 0x01:
        return "shutdown"
    return "enable operation" if controlword & 0x08 else "switch on"


# (state, command) -> next state; pairs not listed keep the state
_TRANSITIONS = {
    ("SWITCH ON DISABLED", "shutdown"): "READY TO SWITCH ON",
    ("READY TO SWITCH ON", "disable voltage"): "SWITCH ON DISABLED",
    ("READY TO SWITCH ON", "quick stop"): "SWITCH ON DISABLED",
    ("READY TO SWITCH ON", "switch on"): "SWITCHED ON",
    ("READY TO SWITCH ON", "enable operation"): "OPERATION ENABLED",
    ("SWITCHED ON", "disable voltage"): "SWITCH ON DISABLED",
    ("SWITCHED ON", "quick stop"): "SWITCH ON DISABLED",
    ("SWITCHED ON", "shutdown"): "READY TO SWITCH ON",
    ("SWITCHED ON", "enable operation"): "OPERATION ENABLED",
    ("OPERATION ENABLED", "disable voltage"): "SWITCH ON DISABLED",
    ("OPERATION ENABLED", "quick stop"): "QUICK STOP ACTIVE",
    ("OPERATION ENABLED", "shutdown"): "READY TO SWITCH ON",
    ("OPERATION ENABLED", "switch on"): "SWITCHED ON",
    ("QUICK STOP ACTIVE", "disable voltage"): "SWITCH ON DISABLED",
    ("QUICK STOP ACTIVE", "enable operation"): "OPERATION ENABLED",
}


@dataclass(frozen=True)
class MockDriveConfig:
    """Behaviour of a simulated drive: first-order position tracking time constant [s] and a velocity cap
    [rad/s] (None: the EDS's max profile velocity 0x607F)."""

    tracking_time_constant_s: float = 0.02
    velocity_limit_rad_s: float | None = None


class MockCia402Drive:
    """One simulated CiA 402 servo drive on a canopen network (motor side: counts as in its EDS)."""

    def __init__(self, node_id: int, dictionary: DriveDictionary, position_rad: float = 0.0,
                 config: MockDriveConfig | None = None, clock: Clock = time.monotonic) -> None:
        self.node = canopen.LocalNode(node_id, dictionary.object_dictionary(node_id))
        self.units = dictionary.units
        self.config = config or MockDriveConfig()
        self.clock = clock
        self._lock = threading.RLock()
        self.state = "SWITCH ON DISABLED"
        self.position = float(position_rad) * self.units.counts_per_rad  # counts
        self.velocity = 0.0  # counts/s
        self.target = self.position
        self.mode = 0
        self.controlword = 0
        self.error_code = 0
        self.limited = False
        self.fault_persists = False
        self.silent = False
        self.stuck_pre_operational = False
        self.sdo_requests_to_drop = 0  # fault injection: this many SDO requests are lost before the server
        self.syncs = 0
        self._pending: dict[int, int] = {}
        self._following_since: float | None = None
        self._last_step = clock()
        od = self.node.object_dictionary
        lo, hi = self.units.position_range_rad
        self._limits = (lo * self.units.counts_per_rad, hi * self.units.counts_per_rad)
        cap = self.units.max_velocity_counts_s
        if self.config.velocity_limit_rad_s is not None:
            cap = self.config.velocity_limit_rad_s * self.units.counts_per_rad
        self._max_velocity = float(cap) if cap else math.inf
        self._following: tuple[int, float] | None = None
        self._supported_modes = int(od[0x6502].default) if 0x6502 in od else 1 << (CSP_MODE - 1)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        # canopen subscribes node.sdo.on_request when the node joins a network: requests pass _on_sdo_request first
        self._serve_sdo = self.node.sdo.on_request
        self.node.sdo.on_request = self._on_sdo_request

    @property
    def node_id(self) -> int:
        """The CANopen node id."""
        return self.node.id

    @property
    def position_rad(self) -> float:
        """Actual motor position [rad], advanced to now."""
        with self._lock:
            self._advance()
            return self.position / self.units.counts_per_rad

    # --- network ------------------------------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        """Join `network` and boot: boot-up message, then pre-operational (heartbeat once 0x1017 is set)."""
        network.add_node(self.node)
        network.subscribe(0x80, self._on_sync)
        network.subscribe(0, self._after_nmt_command)
        self.node.nmt.state = "RESET"
        self.node.nmt.state = "PRE-OPERATIONAL"

    def detach(self) -> None:
        """Stop the heartbeat and leave the network."""
        self.set_silent(False)  # its SDO server subscribed again, which leaving the network unsubscribes
        self.node.nmt.stop_heartbeat()
        network = self.node.network
        if self.node.has_network():
            network.unsubscribe(0x80, self._on_sync)
            network.unsubscribe(0, self._after_nmt_command)
            for pdo_map in [*self.node.rpdo.map.values(), *self.node.tpdo.map.values()]:
                if pdo_map.cob_id in network.subscribers and pdo_map.on_message in network.subscribers[pdo_map.cob_id]:
                    network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
            del network[self.node.id]

    def _after_nmt_command(self, can_id: int, data: bytes, timestamp: float) -> None:
        """Runs after canopen's NMT slave took the command: PDOs are (re)read on entering OPERATIONAL."""
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        nmt = self.node.nmt
        if nmt.state != "OPERATIONAL":
            return
        if self.stuck_pre_operational:
            nmt.state = "PRE-OPERATIONAL"  # the heartbeat goes on reporting it
            return
        with self._lock:
            self.node.rpdo.read()  # the mapping the master wrote over SDO, from this node's own dictionary
            self.node.tpdo.read()
            self._following = self._following_limits()
            for pdo_map in self.node.rpdo.map.values():
                if pdo_map.enabled and self._on_rpdo not in pdo_map.callbacks:
                    pdo_map.add_callback(self._on_rpdo)

    # --- SDO ----------------------------------------------------------------------------------------
    def _live(self, index: int) -> int | None:
        values = {0x6041: self.statusword, 0x6064: int(round(self.position)), 0x606C: int(round(self.velocity)),
                  0x6077: 0, 0x6061: self.mode, 0x603F: self.error_code, 0x1001: 0x01 if self.error_code else 0,
                  0x6060: self.mode, 0x607A: int(round(self.target))}
        return values.get(index)

    def _on_sdo_request(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self._lock:
            if self.sdo_requests_to_drop > 0:
                self.sdo_requests_to_drop -= 1
                return
        self._serve_sdo(can_id, data, timestamp)

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        with self._lock:
            self._advance()
            return self._live(index)

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        value = od.decode_raw(data)
        with self._lock:
            if index == 0x6060:
                if value != 0 and not (value > 0 and self._supported_modes & (1 << (value - 1))):
                    raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
                self.mode = int(value)
            elif index == 0x6040:
                self._apply_controlword(int(value))
            elif index == 0x607A:
                self.target = float(value)

    # --- PDOs and SYNC ------------------------------------------------------------------------------
    def _operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL" and not self.silent

    def _on_rpdo(self, pdo_map) -> None:
        if not self._operational():
            return
        with self._lock:
            for var in pdo_map.map:
                self._pending[var.index] = int(var.raw)

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        if not self._operational():
            return
        with self._lock:
            self._advance()
            pending, self._pending = self._pending, {}
            if 0x6040 in pending:
                self._apply_controlword(pending[0x6040])
            if 0x607A in pending and self.state == "OPERATION ENABLED":
                self.target = float(pending[0x607A])
            self.syncs += 1
            frames = []
            for pdo_map in self.node.tpdo.map.values():
                trans = pdo_map.trans_type
                if not pdo_map.enabled or trans is None or not 1 <= trans <= 240 or self.syncs % trans:
                    continue
                for var in pdo_map.map:
                    value = self._live(var.index)
                    if value is not None:
                        var.raw = value
                frames.append(pdo_map)
        for pdo_map in frames:
            pdo_map.transmit()

    # --- the drive ----------------------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        """The statusword 0x6041 of the present state and motion."""
        word = STATE_BITS[self.state] | SW_REMOTE
        if self.state == "OPERATION ENABLED" and self.mode == CSP_MODE:
            word |= SW_FOLLOWS_COMMAND
            if abs(self.target - self.position) <= 1.0 and self.velocity == 0.0:
                word |= SW_TARGET_REACHED
        if self.limited:
            word |= SW_INTERNAL_LIMIT
        if self._following_since is not None:
            word |= SW_FOLLOWING_ERROR
        return word

    def _apply_controlword(self, controlword: int) -> None:
        rising_reset = bool(controlword & 0x80) and not self.controlword & 0x80
        self.controlword = controlword
        if self.state == "FAULT":
            if rising_reset and not self.fault_persists:
                self.state, self.error_code = "SWITCH ON DISABLED", 0
                self._send_emcy(0x0000)  # "error reset / no error"
            return
        if controlword & 0x80:
            return
        new = _TRANSITIONS.get((self.state, _command(controlword)), self.state)
        if new == "OPERATION ENABLED" and self.state != new:
            self.target = self.position  # a drive enabling holds where it stands
        self.state = new

    def _advance(self) -> None:
        """Step the position loop to the clock: first-order tracking of the clamped target, velocity-capped."""
        now = self.clock()
        dt, self._last_step = now - self._last_step, now
        if dt <= 0:
            return
        if self.state != "OPERATION ENABLED" or self.mode != CSP_MODE:
            self.velocity = 0.0
            return
        lo, hi = self._limits
        goal = min(max(self.target, lo), hi)
        self.limited = goal != self.target
        alpha = 1.0 - math.exp(-dt / self.config.tracking_time_constant_s)
        cap = self._max_velocity * dt
        step = min(max((goal - self.position) * alpha, -cap), cap)
        self.position += step
        self.velocity = step / dt if abs(step) > 1e-9 else 0.0
        self._check_following(now)

    def _following_limits(self) -> tuple[int, float] | None:
        """(window [counts], time out [s]) of 0x6065/0x6066 as configured now; None: no following-error check."""
        od = self.node.object_dictionary
        if 0x6065 not in od:
            return None
        window = int(self.node.sdo[0x6065].raw)
        timeout_s = (int(self.node.sdo[0x6066].raw) if 0x6066 in od else 0) / 1000.0
        return None if window == 0xFFFFFFFF else (window, timeout_s)

    def _check_following(self, now: float) -> None:
        if self._following is None:
            return
        window, timeout_s = self._following
        if abs(self.target - self.position) <= window:
            self._following_since = None
            return
        if self._following_since is None:
            self._following_since = now
        if now - self._following_since >= timeout_s:
            self._enter_fault(FOLLOWING_ERROR_CODE)

    def _enter_fault(self, code: int) -> None:
        self.state, self.error_code, self.velocity = "FAULT", code, 0.0
        self._following_since = None
        self._send_emcy(code, register=0x01)

    def _send_emcy(self, code: int, register: int = 0) -> None:
        if self.node.has_network() and not self.silent:
            self.node.emcy.send(code, register)

    # --- fault injection ----------------------------------------------------------------------------
    def inject_fault(self, code: int = OVER_TEMPERATURE_CODE, persistent: bool = False) -> None:
        """The drive faults now: EMCY `code`, FAULT state, 0x603F = code. persistent: a fault reset fails until
        `clear_fault()`."""
        with self._lock:
            self._advance()
            self.fault_persists = persistent
            self._enter_fault(code)

    def clear_fault(self) -> None:
        """Remove the cause of a persistent fault (a fault reset then succeeds)."""
        with self._lock:
            self.fault_persists = False

    def set_silent(self, silent: bool = True) -> None:
        """Stop (or resume) answering: no heartbeat, no TPDOs, no SDO answers, no EMCY."""
        node = self.node
        with self._lock:
            if silent == self.silent:
                return
            self.silent = silent
            if silent:
                node.nmt.stop_heartbeat()
                node.network.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
            else:
                node.network.subscribe(node.sdo.rx_cobid, node.sdo.on_request)
                heartbeat_ms = int(node.sdo[0x1017].raw)
                if heartbeat_ms:
                    node.nmt.start_heartbeat(heartbeat_ms)


class MockCia402Arm(PlantMock):
    """One simulated CiA 402 drive per joint of `description`, on their own canopen network.

    Drives start at the home pose. `channel` is where a Cia402Arm connects (same `interface`). With a
    `plant`, `camera` renders the drives' actual joint positions. `absent` node ids get no drive (a node that
    does not answer). `drive(node_id)` gives access to fault injection.
    """

    camera_name = "cia402-mock"

    def __init__(self, description: RobotDescription, joint_map: Cia402JointMap | None = None,
                 plant: Plant | None = None, interface: str = "virtual", channel: str | None = None,
                 dictionary: DriveDictionary | None = None, drive_config: MockDriveConfig | None = None,
                 clock: Clock = time.monotonic, absent: Iterable[int] = ()) -> None:
        self.description = description
        self.joint_map = joint_map or Cia402JointMap.default_for(description)
        self.dictionary = dictionary or load_drive_dictionary(self.joint_map.eds)
        self.joint_map.check_fits(description, self.dictionary.units.position_range_rad)
        self.interface = interface
        self.channel = channel if channel is not None else unique_channel("reach-stack-cia402")
        self.plant = plant
        self._plant_lock = threading.Lock()
        home, _ = self.joint_map.to_motor(description.home, np.zeros(description.n_joints))
        skip = set(absent)
        self.drives = {j.node_id: MockCia402Drive(j.node_id, self.dictionary, float(p), drive_config, clock)
                       for j, p in zip(self.joint_map.joints, home, strict=True) if j.node_id not in skip}
        self.network: canopen.Network | None = None
        self._camera: SimCamera | None = None
        self._syncs_heard = 0  # since start(), counted after every drive took the SYNC
        self._heard = threading.Condition()

    def drive(self, node_id: int) -> MockCia402Drive:
        """The drive with `node_id`. Raises KeyError naming the ids there are."""
        if node_id not in self.drives:
            raise KeyError(f"no mock CiA 402 drive with node id {node_id}; drives: {sorted(self.drives)}")
        return self.drives[node_id]

    def start(self) -> MockCia402Arm:
        """Open the bus and boot the drives (idempotent; the drives keep their positions)."""
        if self.network is None:
            network = canopen.Network(open_bus(interface=self.interface, channel=self.channel))
            network.NOTIFIER_CYCLE = 0.05
            network.connect()
            self.network = network
            for drive in self.drives.values():
                drive.attach(network)
            with self._heard:
                self._syncs_heard = 0
            network.subscribe(0x80, self._count_sync)  # after the drives': canopen calls subscribers in order
        return self

    def _count_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self._heard:
            self._syncs_heard += 1
            self._heard.notify_all()

    def wait_for_syncs(self, count: int, timeout_s: float) -> bool:
        """Wait up to `timeout_s` [s] until the drives have taken `count` SYNCs since `start()`: every frame
        sent before the last of them is applied (a drive applies its RPDOs at the SYNC). False on timeout."""
        with self._heard:
            return self._heard.wait_for(lambda: self._syncs_heard >= count, timeout_s)

    def close(self) -> None:
        """Stop the drives and release the bus (idempotent)."""
        network, self.network = self.network, None
        if network is None:
            return
        for drive in self.drives.values():
            drive.detach()
        network.disconnect()

    def joint_positions(self) -> np.ndarray:
        """Actual joint positions [rad] of the drives (the home pose for an absent one)."""
        home, _ = self.joint_map.to_motor(self.description.home, np.zeros(self.description.n_joints))
        motor = np.array([self.drives[j.node_id].position_rad if j.node_id in self.drives else home[i]
                          for i, j in enumerate(self.joint_map.joints)])
        q, _ = self.joint_map.to_joint(motor, np.zeros_like(motor))
        return q


class MockCia402CanArm(MockOwner, Cia402Arm):
    """A Cia402Arm with its own MockCia402Arm on a private virtual channel: CANopen end to end, no hardware.

    `connect()` starts the drives, then connects; `close()` closes both (and the plant when `owns_plant`).
    `mock` gives access to fault injection.
    """

    def __init__(self, description: RobotDescription, config: ArmConfig | None = None,
                 cia402_config: Cia402ArmConfig | None = None, plant: Plant | None = None,
                 drive_config: MockDriveConfig | None = None, owns_plant: bool = False,
                 absent: Iterable[int] = ()) -> None:
        cfg = cia402_config or Cia402ArmConfig(sdo_timeout_s=MOCK_SDO_TIMEOUT_S)
        jmap = cfg.joint_map if isinstance(cfg.joint_map, Cia402JointMap) else (
            Cia402JointMap.load(cfg.joint_map) if cfg.joint_map is not None else
            Cia402JointMap.default_for(description))
        interface = cfg.interface or "virtual"
        self.mock = MockCia402Arm(description, jmap, plant, interface=interface, channel=cfg.channel,
                                  dictionary=load_drive_dictionary(cfg.eds or jmap.eds), drive_config=drive_config,
                                  absent=absent)
        cfg = replace(cfg, interface=interface, channel=self.mock.channel, joint_map=jmap)
        self._owns_plant = owns_plant
        super().__init__(description, config, cfg, camera=self.mock.camera)
        self._syncs_at_connect = 0

    def _driver_connect(self) -> None:
        self._syncs_at_connect = self.stats.syncs_sent
        super()._driver_connect()

    def _before_mock_close(self) -> None:
        """The drives take the stop cycle in flight before they leave the bus, as drives on a wire would: on a
        loaded machine their notifier thread can trail the arm by more than the close takes."""
        self.mock.wait_for_syncs(self.stats.syncs_sent - self._syncs_at_connect, MOCK_SDO_TIMEOUT_S)
