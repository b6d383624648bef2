"""The MIT actuator protocol (MIT Mini Cheetah drive; Damiao, CubeMars AK, CyberGear MIT mode).

Command (8 bytes, sent to the motor's CAN id), big-endian bit fields:

    p[15:8] | p[7:0] | v[11:4] | v[3:0] kp[11:8] | kp[7:0] | kd[11:4] | kd[3:0] t[11:8] | t[7:0]

position 16 bit, velocity 12, kp 12, kd 12, feed-forward torque 12, each a linear map of
[min, max] of the motor model onto 0..2^bits-1. Special frames: seven 0xFF then 0xFC (enable),
0xFD (disable), 0xFE (set zero).

Feedback layouts (registry `FEEDBACK_LAYOUTS`):
- "mit":      6 or 8 bytes: id | p[15:8] | p[7:0] | v[11:4] | v[3:0] t[11:8] | t[7:0] (| 2 ignored bytes)
- "damiao":   8 bytes: err<<4 | id&0xF | p16 | v12 t12 | T_mos [°C] | T_rotor [°C]; err 0 = disabled,
              1 = enabled, 8..0xE = faults
- "cubemars": 8 bytes: id | p16 | v12 t12 | temperature [°C, int8] | error code (0 = none)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from hal.can.codec import Codec, EncodedCommand, Feedback, MotorCommand, Special
from hal.can.errors import FrameError, MotorModelError
from hal.can.motor_models import MotorModel
from hal.errors import InvalidCommandError

_SPECIAL_PREFIX = b"\xff" * 7
_SPECIAL_CODES = {Special.ENABLE: 0xFC, Special.DISABLE: 0xFD, Special.SET_ZERO: 0xFE}
_SPECIAL_BY_CODE = {v: k for k, v in _SPECIAL_CODES.items()}
_COMMAND_BITS = (("p", 16), ("v", 12), ("kp", 12), ("kd", 12), ("t", 12))


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> tuple[int, bool]:
    """Map x in [lo, hi] onto 0..2^bits-1 (rounded); values outside are clamped. Returns (u, clamped)."""
    clamped = x < lo or x > hi
    x = min(max(x, lo), hi)
    top = (1 << bits) - 1
    return int(round((x - lo) * top / (hi - lo))), clamped


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Inverse of `float_to_uint` (exact at the grid points)."""
    return lo + u * (hi - lo) / ((1 << bits) - 1)


def quantisation_step(lo: float, hi: float, bits: int) -> float:
    """Spacing of the grid of a `bits`-wide field over [lo, hi]."""
    return (hi - lo) / ((1 << bits) - 1)


@dataclass(frozen=True)
class _Extras:
    """What a layout adds beyond p/v/t: id, temperatures, error code, fault, enabled."""

    motor_id: int
    temperature_c: float | None = None
    rotor_temperature_c: float | None = None
    error_code: int | None = None
    fault: str | None = None
    enabled: bool | None = None


@dataclass(frozen=True)
class FeedbackLayout:
    """How one family packs id, temperatures and errors around the p/v/t fields."""

    lengths: tuple[int, ...]
    id_mask: int
    decode_extras: Callable[[bytes], _Extras]
    encode_extras: Callable[[Feedback], tuple[int, bytes]]  # -> (byte 0, trailing bytes)


DAMIAO_ERRORS = {
    0x8: "over-voltage (0x8)",
    0x9: "under-voltage (0x9)",
    0xA: "over-current (0xA)",
    0xB: "MOS over-temperature (0xB)",
    0xC: "coil over-temperature (0xC)",
    0xD: "communication lost (0xD)",
    0xE: "overload (0xE)",
}
CUBEMARS_ERRORS = {
    1: "motor over-temperature (1)",
    2: "over-current (2)",
    3: "over-voltage (3)",
    4: "under-voltage (4)",
    5: "encoder fault (5)",
    6: "MOSFET over-temperature (6)",
    7: "motor lock-up (7)",
}
# Codes a drive sends for an over-temperature, used by fault injection in the mock.
OVER_TEMPERATURE_CODE = {"damiao": 0xC, "cubemars": 1}


def _damiao_decode(data: bytes) -> _Extras:
    code = data[0] >> 4
    if code not in (0, 1) and code not in DAMIAO_ERRORS:
        raise FrameError(f"damiao feedback: unknown error code 0x{code:X} in byte 0")
    return _Extras(
        motor_id=data[0] & 0x0F,
        temperature_c=float(data[6]),
        rotor_temperature_c=float(data[7]),
        error_code=code,
        fault=DAMIAO_ERRORS.get(code),
        enabled=code == 1,
    )


def _byte(value: float | None, lo: int, hi: int) -> int:
    return int(min(max(round(value if value is not None else 0.0), lo), hi))


def _damiao_encode(fb: Feedback) -> tuple[int, bytes]:
    code = fb.error_code if fb.error_code is not None else (1 if fb.enabled else 0)
    first = ((code & 0xF) << 4) | (fb.motor_id & 0x0F)
    return first, bytes([_byte(fb.temperature_c, 0, 255), _byte(fb.rotor_temperature_c, 0, 255)])


def _cubemars_decode(data: bytes) -> _Extras:
    code = data[7]
    if code != 0 and code not in CUBEMARS_ERRORS:
        raise FrameError(f"cubemars feedback: unknown error code {code} in byte 7")
    temp = data[6] - 256 if data[6] > 127 else data[6]
    return _Extras(
        motor_id=data[0], temperature_c=float(temp), error_code=code, fault=CUBEMARS_ERRORS.get(code)
    )


def _cubemars_encode(fb: Feedback) -> tuple[int, bytes]:
    temp = _byte(fb.temperature_c, -128, 127) & 0xFF
    return fb.motor_id & 0xFF, bytes([temp, (fb.error_code or 0) & 0xFF])


def _mit_decode(data: bytes) -> _Extras:
    return _Extras(motor_id=data[0])


def _mit_encode(fb: Feedback) -> tuple[int, bytes]:
    return fb.motor_id & 0xFF, b""


FEEDBACK_LAYOUTS: dict[str, FeedbackLayout] = {
    "mit": FeedbackLayout((6, 8), 0xFF, _mit_decode, _mit_encode),
    "damiao": FeedbackLayout((8,), 0x0F, _damiao_decode, _damiao_encode),
    "cubemars": FeedbackLayout((8,), 0xFF, _cubemars_decode, _cubemars_encode),
}


class MitCodec(Codec):
    """MIT-protocol codec for one motor model (its ranges and feedback layout)."""

    name = "mit"

    def __init__(self, model: MotorModel) -> None:
        super().__init__(model)
        try:
            self.layout = FEEDBACK_LAYOUTS[model.feedback_layout]
        except KeyError:
            raise MotorModelError(
                f"motor model '{model.name}': feedback_layout '{model.feedback_layout}' "
                "is not an MIT layout; "
                f"valid layouts: {', '.join(sorted(FEEDBACK_LAYOUTS))}"
            ) from None

    # --- host side ---------------------------------------------------------------------------
    def encode_command(self, command: MotorCommand) -> EncodedCommand:
        values = (command.position_rad, command.velocity_rad_s, command.kp, command.kd, command.torque_nm)
        if not all(math.isfinite(v) for v in values):
            raise InvalidCommandError(f"MIT command needs finite values, got {command}")
        ints, clamped = [], []
        for (key, bits), value in zip(_COMMAND_BITS, values, strict=True):
            u, was_clamped = float_to_uint(value, *self.model.range_of(key), bits)
            ints.append(u)
            if was_clamped:
                clamped.append(key)
        p, v, kp, kd, t = ints
        data = bytes(
            [
                p >> 8,
                p & 0xFF,
                v >> 4,
                ((v & 0xF) << 4) | (kp >> 8),
                kp & 0xFF,
                kd >> 4,
                ((kd & 0xF) << 4) | (t >> 8),
                t & 0xFF,
            ]
        )
        return EncodedCommand(data, tuple(clamped))

    def special_frame(self, kind: Special) -> bytes:
        return _SPECIAL_PREFIX + bytes([_SPECIAL_CODES[kind]])

    def decode_feedback(self, data: bytes) -> Feedback:
        data = bytes(data)
        if len(data) not in self.layout.lengths:
            raise FrameError(
                f"{self.model.feedback_layout} feedback must be {self.layout.lengths} bytes, got {len(data)}"
            )
        extras = self.layout.decode_extras(data)
        p = (data[1] << 8) | data[2]
        v = (data[3] << 4) | (data[4] >> 4)
        t = ((data[4] & 0xF) << 8) | data[5]
        m = self.model
        return Feedback(
            motor_id=extras.motor_id,
            position_rad=uint_to_float(p, m.p_min_rad, m.p_max_rad, 16),
            velocity_rad_s=uint_to_float(v, m.v_min_rad_s, m.v_max_rad_s, 12),
            torque_nm=uint_to_float(t, m.t_min_nm, m.t_max_nm, 12),
            temperature_c=extras.temperature_c,
            rotor_temperature_c=extras.rotor_temperature_c,
            error_code=extras.error_code,
            fault=extras.fault,
            enabled=extras.enabled,
        )

    def feedback_motor_id(self, motor_id: int) -> int:
        return motor_id & self.layout.id_mask

    # --- drive side --------------------------------------------------------------------------
    def classify(self, data: bytes) -> Special | None:
        if len(data) == 8 and bytes(data[:7]) == _SPECIAL_PREFIX:
            return _SPECIAL_BY_CODE.get(data[7])
        return None

    def decode_command(self, data: bytes) -> MotorCommand:
        data = bytes(data)
        if len(data) != 8:
            raise FrameError(f"MIT command must be 8 bytes, got {len(data)}")
        p = (data[0] << 8) | data[1]
        v = (data[2] << 4) | (data[3] >> 4)
        kp = ((data[3] & 0xF) << 8) | data[4]
        kd = (data[5] << 4) | (data[6] >> 4)
        t = ((data[6] & 0xF) << 8) | data[7]
        m = self.model
        return MotorCommand(
            position_rad=uint_to_float(p, m.p_min_rad, m.p_max_rad, 16),
            velocity_rad_s=uint_to_float(v, m.v_min_rad_s, m.v_max_rad_s, 12),
            kp=uint_to_float(kp, m.kp_min, m.kp_max, 12),
            kd=uint_to_float(kd, m.kd_min, m.kd_max, 12),
            torque_nm=uint_to_float(t, m.t_min_nm, m.t_max_nm, 12),
        )

    def encode_feedback(self, feedback: Feedback) -> bytes:
        m = self.model
        p, _ = float_to_uint(feedback.position_rad, m.p_min_rad, m.p_max_rad, 16)
        v, _ = float_to_uint(feedback.velocity_rad_s, m.v_min_rad_s, m.v_max_rad_s, 12)
        t, _ = float_to_uint(feedback.torque_nm, m.t_min_nm, m.t_max_nm, 12)
        first, tail = self.layout.encode_extras(feedback)
        body = bytes([first, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF])
        return body + tail
