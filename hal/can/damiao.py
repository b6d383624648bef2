"""Damiao drives' register protocol: reading a drive's control mode, versions and value ranges.

Damiao DM-J drives answer register requests on CAN id 0x7FF in every control mode:

    request (to 0x7FF):        id[7:0] | id[15:8] | 0x33 | RID | 0 | 0 | 0 | 0
    reply (on the MST_ID):     id[7:0] | id[15:8] | 0x33 | RID | value (4 bytes, little-endian)

`id` is the drive's command id (ESC_ID), the reply arrives on its feedback id (MST_ID). Values
are uint32 for ids, modes and versions, float32 for everything else (e.g. PMAX [rad]).
CTRL_MODE (RID 10): 1 MIT, 2 position-velocity, 3 velocity, 4 position-force. A drive in another
mode than MIT still answers MIT frames with feedback but reads their bytes as its own mode's
command: the register is the only way to tell.
"""

from __future__ import annotations

import enum
import struct

REGISTER_ID = 0x7FF
READ = 0x33


class Register(enum.IntEnum):
    """Register ids (RID) this stack reads."""

    MST_ID = 7
    ESC_ID = 8
    CTRL_MODE = 10
    HW_VER = 13
    SW_VER = 14
    PMAX = 21
    VMAX = 22
    TMAX = 23


_INT_REGISTERS = frozenset({Register.MST_ID, Register.ESC_ID, Register.CTRL_MODE, Register.HW_VER, Register.SW_VER})

# CTRL_MODE values and the names this stack uses for them.
CONTROL_MODES = {1: "mit", 2: "pos_vel", 3: "vel", 4: "pos_force"}
MODE_CODES = {name: code for code, name in CONTROL_MODES.items()}


def read_request(motor_id: int, register: Register) -> bytes:
    """Payload of a register read for drive `motor_id` (send it to REGISTER_ID)."""
    return bytes([motor_id & 0xFF, (motor_id >> 8) & 0xFF, READ, int(register), 0, 0, 0, 0])


def parse_request(data: bytes) -> tuple[int, int] | None:
    """(motor id, RID) of a register read request, or None when `data` is not one (drive side)."""
    if len(data) != 8 or data[2] != READ:
        return None
    return data[0] | (data[1] << 8), data[3]


def encode_reply(motor_id: int, register: int, value: int | float) -> bytes:
    """Payload of a register reply (drive side): uint32 or float32, little-endian."""
    body = struct.pack("<I", int(value)) if register in _INT_REGISTERS else struct.pack("<f", float(value))
    return bytes([motor_id & 0xFF, (motor_id >> 8) & 0xFF, READ, register]) + body


def parse_reply(data: bytes) -> tuple[int, int, int | float] | None:
    """(motor id, RID, value) of a register reply, or None when `data` is not one."""
    if len(data) != 8 or data[2] != READ:
        return None
    register = data[3]
    raw = bytes(data[4:8])
    value: int | float = struct.unpack("<I", raw)[0] if register in _INT_REGISTERS else struct.unpack("<f", raw)[0]
    return data[0] | (data[1] << 8), register, value


def mode_name(code: int | float) -> str:
    """The stack's name of a CTRL_MODE value ("unknown (7)" for values Damiao does not define)."""
    return CONTROL_MODES.get(int(code), f"unknown ({int(code)})")


def version_text(value: int | float) -> str:
    """A version register as text (Damiao versions are plain integers, e.g. 5011)."""
    return str(int(value))
