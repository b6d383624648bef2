"""The MIT-protocol probers of hal.can.scan: Damiao register reads and the MIT disable probe.

Frames go out as CAN FD when the bus is an FD bus (`bus.protocol`), classic otherwise; only
standard-id data frames from other nodes (`is_rx`) count as answers.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import can

from hal.can.damiao import REGISTER_ID, Register, mode_name, parse_reply, read_request, version_text
from hal.can.errors import CanBusError
from hal.can.motor_models import MotorModel
from hal.can.scan import MotorInfo, matching_models

_SPECIAL_DISABLE = b"\xff" * 7 + b"\xfd"
_DETAIL_REGISTERS = (Register.SW_VER, Register.HW_VER, Register.PMAX, Register.VMAX, Register.TMAX)
_REGISTER_IDS = frozenset(int(r) for r in Register)


def send_probe(bus: can.BusABC, arbitration_id: int, data: bytes, timeout_s: float) -> None:
    """Send one probe frame (FD on an FD bus). Raises CanBusError saying what to check."""
    fd = bus.protocol is can.CanProtocol.CAN_FD
    msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)
    try:
        bus.send(msg, timeout=timeout_s)
    except (can.CanError, OSError) as exc:
        raise CanBusError(f"sending a probe frame to id 0x{arbitration_id:03X} failed: {exc}; check that the "
                          "interface is up, its bitrate matches the drives' and the bus is terminated") from None


def _answers(bus: can.BusABC, until_s: float):
    """Frames from other nodes until `until_s` (perf_counter); the caller stops early."""
    while (left := until_s - time.perf_counter()) > 0:
        msg = bus.recv(timeout=left)
        if msg is None:
            continue
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or not msg.is_rx:
            continue
        yield msg


def read_registers(bus: can.BusABC, ids: Sequence[int], register: Register,
                   timeout_s: float) -> dict[int, tuple[int, int | float]]:
    """{motor id: (feedback id, value)} of the Damiao drives among `ids` that answered a read of `register`."""
    for motor_id in ids:
        send_probe(bus, REGISTER_ID, read_request(motor_id, register), timeout_s)
    pending, out = set(ids), {}
    for msg in _answers(bus, time.perf_counter() + timeout_s):
        reply = parse_reply(bytes(msg.data))
        if reply is not None and reply[0] in pending and reply[1] == register:
            out[reply[0]] = (msg.arbitration_id, reply[2])
            pending.discard(reply[0])
            if not pending:
                break
    return out


class DamiaoProber:
    """Damiao register reads: control mode, versions, value ranges, feedback id. Read-only."""

    name = "damiao"
    protocol = "mit"
    passive = True
    how_to_switch = ("Switch a Damiao drive to MIT mode with Damiao's debugging tool (register CTRL_MODE, RID 10, "
                     "= 1) and save its parameters.")

    def reads_mode_of(self, model: MotorModel) -> bool:
        """Damiao-layout models (their drives answer register reads)."""
        return model.feedback_layout == "damiao"

    def probe(self, bus: can.BusABC, ids: Sequence[int], timeout_s: float, detail: bool = True) -> dict[int, MotorInfo]:
        """CTRL_MODE of every id; with `detail`, versions and PMAX/VMAX/TMAX of those that answered."""
        modes = read_registers(bus, [i for i in ids if i != REGISTER_ID], Register.CTRL_MODE, timeout_s)
        values: dict[Register, dict[int, tuple[int, int | float]]] = {}
        if detail and modes:
            for register in _DETAIL_REGISTERS:
                values[register] = read_registers(bus, sorted(modes), register, timeout_s)
        out = {}
        for motor_id, (feedback_id, mode) in modes.items():
            got = {r: v[motor_id][1] for r, v in values.items() if motor_id in v}
            ranges = None
            if all(r in got for r in (Register.PMAX, Register.VMAX, Register.TMAX)):
                ranges = (float(got[Register.PMAX]), float(got[Register.VMAX]), float(got[Register.TMAX]))
            models = matching_models(ranges, "damiao") if ranges else []
            out[motor_id] = MotorInfo(
                motor_id=motor_id, protocol=self.protocol, found_by=(self.name,), feedback_id=feedback_id,
                family="damiao", control_mode=mode_name(mode),
                model=",".join(models) or None,
                firmware=version_text(got[Register.SW_VER]) if Register.SW_VER in got else None,
                hardware=version_text(got[Register.HW_VER]) if Register.HW_VER in got else None,
                ranges=ranges)
        return out


class MitProber:
    """A disable frame to each id, one at a time: every MIT drive answers with a feedback frame.

    Not passive: a drive that answers is disabled (goes limp). The mode is not told: a Damiao
    drive in another mode answers the same way (the "damiao" prober reads it).
    """

    name = "mit"
    protocol = "mit"
    passive = False
    how_to_switch = "Switch the drive to MIT mode with its maker's tool."

    def reads_mode_of(self, model: MotorModel) -> bool:
        """Never: an MIT answer does not say the drive's mode."""
        return False

    def probe(self, bus: can.BusABC, ids: Sequence[int], timeout_s: float, detail: bool = True) -> dict[int, MotorInfo]:
        """{id: MotorInfo with feedback id and raw feedback} of every id that answered within `timeout_s`."""
        out = {}
        for motor_id in ids:
            if motor_id == REGISTER_ID:
                continue
            send_probe(bus, motor_id, _SPECIAL_DISABLE, timeout_s)
            for msg in _answers(bus, time.perf_counter() + timeout_s):
                data = bytes(msg.data)
                if len(data) in (6, 8) and _carries_id(data, motor_id) and not _is_register_reply(data, motor_id):
                    out[motor_id] = MotorInfo(motor_id=motor_id, protocol=self.protocol, found_by=(self.name,),
                                              feedback_id=msg.arbitration_id, feedback=data)
                    break
        return out


def _carries_id(data: bytes, motor_id: int) -> bool:
    """The MIT layouts put the id in byte 0 (Damiao: its low nibble, the error code above)."""
    return data[0] == motor_id & 0xFF or (data[0] & 0x0F) == (motor_id & 0x0F)


def _is_register_reply(data: bytes, motor_id: int) -> bool:
    """A late Damiao register reply of this motor (a feedback frame looks like one only at p ~ PMIN)."""
    reply = parse_reply(data)
    return reply is not None and reply[0] == motor_id and reply[1] in _REGISTER_IDS
