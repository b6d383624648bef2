"""The CiA 402 prober of hal.can.scan: SDO uploads through canopen's SDO client (`RemoteNode`), read-only.

Per node id (1..127; other ids are skipped): device type 0x1000 (all ids at once, one SDO timeout for the
round), then from the nodes that answered: mode of operation display 0x6061 and, with `detail`, device
name / hardware / software version 0x1008-0x100A, statusword 0x6041, position actual value 0x6064,
supported drive modes 0x6502, encoder resolution 0x608F. An object a node lacks (SDO abort) reads as None.
Uploads change no drive's state, so the prober is passive.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hal.can.cia402.drive import CIA402_PROFILE, CSP_MODE, DriveUnits
from hal.can.cia402.joint_map import MAX_NODE_ID
from hal.can.errors import CanBusError
from hal.can.motor_models import MotorModel
from hal.can.scan import MotorInfo

SDO_RESPONSE_BASE = 0x580
"""A node answers SDO requests on COB-ID 0x580 + node id (CiA 301 predefined connection set)."""
MODE_NAMES = {0: "none", 1: "pp", 2: "vl", 3: "pv", 4: "tq", 6: "hm", 7: "ip", 8: "csp", 9: "csv", 10: "cst"}
"""Modes of operation (0x6060/0x6061, CiA 402) by short name; "csp" (8) is the one this backend drives."""
MODE_TITLES = {"none": "no mode", "pp": "profile position", "vl": "velocity", "pv": "profile velocity",
               "tq": "profile torque", "hm": "homing", "ip": "interpolated position",
               "csp": "cyclic synchronous position", "csv": "cyclic synchronous velocity",
               "cst": "cyclic synchronous torque"}
_DEVICE_KINDS = {0x01: "frequency converter", 0x02: "servo drive", 0x03: "stepper motor drive",
                 0xFF: "multiple device module"}
_CSP_SUPPORTED_BIT = 1 << (CSP_MODE - 1)
_MAX_WORKERS = 32
_SDO_LOG = logging.getLogger("canopen.sdo.client")


def mode_name(value: int) -> str:
    """The short name of a mode of operation ("csp"); "mfr-1" for a manufacturer's (negative) mode."""
    if value in MODE_NAMES:
        return MODE_NAMES[value]
    return f"mfr{value}" if value < 0 else f"mode{value}"


def mode_value(name: str) -> int:
    """A mode of operation from its short name or number ("pp", "1"). Raises ValueError listing the names."""
    for value, text in MODE_NAMES.items():
        if name == text:
            return value
    try:
        return int(name, 0)
    except ValueError:
        raise ValueError(f"unknown CiA 402 mode {name!r}; use one of {', '.join(MODE_NAMES.values())} or a "
                         "number") from None


@dataclass(frozen=True)
class NodeReading:
    """What the SDO reads of one node gave; None where the node lacks the object (or it was not read).

    device_type: 0x1000 (low word: the profile, 402; bits 16-23: the kind of drive). mode: 0x6061.
    position_counts: 0x6064 [drive counts]. supported_modes: 0x6502 (bit 7: CSP). error_code: 0x603F.
    encoder: 0x608F:1 / 0x608F:2 (increments, motor revolutions).
    """

    node_id: int
    device_type: int | None
    name: str | None = None
    hardware: str | None = None
    software: str | None = None
    mode: int | None = None
    statusword: int | None = None
    position_counts: int | None = None
    supported_modes: int | None = None
    error_code: int | None = None
    encoder: tuple[int | None, int | None] = (None, None)

    @property
    def profile(self) -> int | None:
        """The CANopen device profile (402 for drives), None without a device type."""
        return None if self.device_type is None else self.device_type & 0xFFFF

    @property
    def is_cia402(self) -> bool:
        """True when the device type names the CiA 402 profile."""
        return self.profile == CIA402_PROFILE

    @property
    def supports_csp(self) -> bool | None:
        """Whether 0x6502 lists cyclic synchronous position mode (None: the node has no 0x6502)."""
        return None if self.supported_modes is None else bool(self.supported_modes & _CSP_SUPPORTED_BIT)

    @property
    def faulted(self) -> bool:
        """The statusword's fault bit (bit 3)."""
        return self.statusword is not None and bool(self.statusword & 0x0008)


class SdoReader:
    """canopen's SDO client on a bus the caller owns (the bus stays open after `close()`).

    read(node_id, index, subindex) -> the raw bytes, or None when the node aborts (it lacks the object)
    or does not answer within `timeout_s` [s]. Raises CanBusError when the bus refuses a request frame.
    """

    def __init__(self, bus: can.BusABC, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = min(0.05, timeout_s)
        self.network.connect()  # the bus is given: this starts canopen's receive notifier only
        self._nodes: dict[int, canopen.RemoteNode] = {}
        _SDO_LOG.addFilter(_quiet_timeouts)

    def _node(self, node_id: int) -> canopen.RemoteNode:
        if node_id not in self._nodes:
            node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
            self.network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = self.timeout_s
            node.sdo.MAX_RETRIES = 1  # canopen counts the first request: one request, one timeout per read
            self._nodes[node_id] = node
        return self._nodes[node_id]

    def prepare(self, node_ids: Sequence[int]) -> None:
        """Subscribe the SDO clients of `node_ids` (before reading them from several threads)."""
        for node_id in node_ids:
            self._node(node_id)

    def _upload(self, node_id: int, index: int, subindex: int) -> bytes:
        try:
            return self._node(node_id).sdo.upload(index, subindex)
        except (can.CanError, OSError) as exc:
            raise CanBusError(f"sending an SDO request to node {node_id} (COB-ID 0x{0x600 + node_id:03X}) failed: "
                              f"{exc}; check that the interface is up, its bitrate matches the drives' and the bus "
                              "is terminated") from None

    def read(self, node_id: int, index: int, subindex: int = 0) -> bytes | None:
        """Upload index:subindex of `node_id` (raw bytes); None on an SDO abort or no answer."""
        try:
            return self._upload(node_id, index, subindex)
        except (SdoAbortedError, SdoCommunicationError):
            return None

    def answers(self, node_id: int, index: int) -> tuple[bool, bytes | None]:
        """(whether the node answered at all, its bytes): an SDO abort is an answer without bytes."""
        try:
            return True, self._upload(node_id, index, 0)
        except SdoAbortedError:
            return True, None
        except SdoCommunicationError:
            return False, None

    def close(self) -> None:
        """Stop canopen's notifier; the bus stays the caller's."""
        _SDO_LOG.removeFilter(_quiet_timeouts)
        if self.network.notifier is not None:
            self.network.notifier.stop(self.timeout_s + 0.1)
            self.network.notifier = None


def _quiet_timeouts(record: logging.LogRecord) -> bool:
    """Drop canopen's log line for a timed-out read: an absent node is what a scan expects."""
    return "aborted by client" not in record.getMessage()


@contextlib.contextmanager
def sdo_reader(bus: can.BusABC, timeout_s: float) -> Iterator[SdoReader]:
    """An SdoReader on `bus`, closed on exit."""
    reader = SdoReader(bus, timeout_s)
    try:
        yield reader
    finally:
        reader.close()


def _uint(data: bytes | None, size: int) -> int | None:
    return None if data is None or len(data) < size else int.from_bytes(data[:size], "little")


def _int(data: bytes | None, size: int) -> int | None:
    return None if data is None or len(data) < size else int.from_bytes(data[:size], "little", signed=True)


def _text(data: bytes | None) -> str | None:
    return None if data is None else (data.decode("latin-1").rstrip("\x00 ").strip() or None)


def read_nodes(bus: can.BusABC, ids: Sequence[int], timeout_s: float, detail: bool = True) -> dict[int, NodeReading]:
    """{node id: NodeReading} of the ids among `ids` (1..127) that answered an SDO read of 0x1000.

    Raises CanBusError when the bus refuses a request frame.
    """
    node_ids = [i for i in ids if 1 <= i <= MAX_NODE_ID]
    if not node_ids:
        return {}
    with sdo_reader(bus, timeout_s) as reader:
        reader.prepare(node_ids)
        with ThreadPoolExecutor(max_workers=min(len(node_ids), _MAX_WORKERS)) as pool:
            first = dict(zip(node_ids, pool.map(lambda n: reader.answers(n, 0x1000), node_ids), strict=True))
        out = {}
        for node_id, (answered, data) in first.items():
            if answered:
                out[node_id] = _read_node(reader, node_id, _uint(data, 4), detail)
    return out


def _read_node(reader: SdoReader, node_id: int, device_type: int | None, detail: bool) -> NodeReading:
    read = reader.read
    reading = NodeReading(node_id, device_type, mode=_int(read(node_id, 0x6061), 1))
    if not detail:
        return reading
    statusword = _uint(read(node_id, 0x6041), 2)
    return NodeReading(
        node_id, device_type, name=_text(read(node_id, 0x1008)), hardware=_text(read(node_id, 0x1009)),
        software=_text(read(node_id, 0x100A)), mode=reading.mode, statusword=statusword,
        position_counts=_int(read(node_id, 0x6064), 4), supported_modes=_uint(read(node_id, 0x6502), 4),
        error_code=_uint(read(node_id, 0x603F), 2) if statusword is not None and statusword & 0x0008 else None,
        encoder=(_uint(read(node_id, 0x608F, 1), 4), _uint(read(node_id, 0x608F, 2), 4)))


def motor_info(reading: NodeReading, units: DriveUnits | None = None) -> MotorInfo:
    """The scan's MotorInfo of one node: protocol "cia402" (another CANopen profile: "canopen"), the kind
    of drive as family, the mode's short name, 0x1008 as model, 0x100A / 0x1009 as firmware / hardware, and
    the motor position [rad] where `units` are known."""
    device_type = reading.device_type
    if reading.is_cia402:
        protocol, family = "cia402", _DEVICE_KINDS.get((device_type or 0) >> 16 & 0xFF, "CiA 402 device")
    else:
        protocol, family = "canopen", None if reading.profile is None else f"CiA {reading.profile} device"
    position = None
    if units is not None and reading.position_counts is not None:
        position = units.to_rad(reading.position_counts)
    return MotorInfo(
        motor_id=reading.node_id, protocol=protocol, found_by=("cia402",),
        feedback_id=SDO_RESPONSE_BASE + reading.node_id, family=family,
        control_mode=None if reading.mode is None else mode_name(reading.mode), model=reading.name,
        firmware=reading.software, hardware=reading.hardware, position_rad=position)


class Cia402Prober:
    """SDO reads of CANopen nodes (hal.can.scan's Prober): device type, names, versions, mode. Read-only.

    units: the drives' units (from their EDS) to give positions in motor radians; None: no position.
    """

    name = "cia402"
    protocol = "cia402"
    passive = True
    how_to_switch = ("A CiA 402 arm writes mode of operation 0x6060 := 8 (cyclic synchronous position) itself at "
                     "connect; a drive whose supported drive modes 0x6502 lack bit 7 (CSP) needs a drive or firmware "
                     "with CSP.")

    def __init__(self, units: DriveUnits | None = None) -> None:
        self.units = units

    def reads_mode_of(self, model: MotorModel) -> bool:
        """Never for an MIT motor model: CiA 402 drives are described by their EDS, not a motor model."""
        return False

    def probe(self, bus: can.BusABC, ids: Sequence[int], timeout_s: float, detail: bool = True) -> dict[int, MotorInfo]:
        """{node id: MotorInfo} of every node among `ids` that answered within `timeout_s` [s] per read.

        Raises CanBusError when the bus refuses a request frame.
        """
        return {i: motor_info(r, self.units) for i, r in read_nodes(bus, ids, timeout_s, detail).items()}
