"""The protocol codec interface and a registry of codecs by name.

A codec turns joint-space-free motor values (motor side, after the joint map) into CAN
payloads and back. One codec instance serves one motor model (its value ranges). The
MIT actuator protocol ("mit") is the first codec; a CiA 402 codec registers the same way.
Codecs are looked up lazily (name -> "module:Class"), like python-can's interfaces.
"""

from __future__ import annotations

import enum
import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

from hal.can.errors import UnknownCodecError
from hal.can.motor_models import MotorModel


@dataclass(frozen=True)
class MotorCommand:
    """One impedance command at the motor: p [rad], v [rad/s], gains, feed-forward torque [N·m]."""

    position_rad: float
    velocity_rad_s: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    torque_nm: float = 0.0


@dataclass(frozen=True)
class EncodedCommand:
    """A command payload and the names of the fields that were clamped into range (empty if none)."""

    data: bytes
    clamped: tuple[str, ...] = ()


@dataclass(frozen=True)
class Feedback:
    """One decoded feedback frame (motor side). Optional fields are None where the family lacks them.

    `fault` is a human-readable drive error ("coil over-temperature (0xC)") or None when healthy;
    `enabled` is the drive's reported enable state where the family reports it.
    """

    motor_id: int
    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    temperature_c: float | None = None
    rotor_temperature_c: float | None = None
    error_code: int | None = None
    fault: str | None = None
    enabled: bool | None = None


class Special(enum.Enum):
    """The special (non-motion) command frames."""

    ENABLE = "enable"
    DISABLE = "disable"
    SET_ZERO = "set_zero"


class Codec(ABC):
    """Encode commands / decode feedback for one motor model.

    Host side: `encode_command`, `special_frame`, `decode_feedback`.
    Drive side (used by the simulated motors): `decode_command`, `classify`, `encode_feedback`.
    """

    name: ClassVar[str]

    def __init__(self, model: MotorModel) -> None:
        self.model = model

    @abstractmethod
    def encode_command(self, command: MotorCommand) -> EncodedCommand:
        """Payload of `command`; out-of-range values are clamped and named in `.clamped`.

        Raises hal.errors.InvalidCommandError for NaN/inf values.
        """

    @abstractmethod
    def special_frame(self, kind: Special) -> bytes:
        """Payload of an enable / disable / set-zero frame."""

    @abstractmethod
    def decode_feedback(self, data: bytes) -> Feedback:
        """Decode a feedback payload. Raises FrameError (and nothing else) for invalid bytes."""

    @abstractmethod
    def feedback_motor_id(self, motor_id: int) -> int:
        """The id as it appears inside this family's feedback frames (e.g. the low nibble)."""

    @abstractmethod
    def classify(self, data: bytes) -> Special | None:
        """The special frame `data` is, or None for a motion command."""

    @abstractmethod
    def decode_command(self, data: bytes) -> MotorCommand:
        """Decode a motion command payload (drive side). Raises FrameError for invalid bytes."""

    @abstractmethod
    def encode_feedback(self, feedback: Feedback) -> bytes:
        """Payload of a feedback frame (drive side); values are clamped into the model's ranges."""


_CODECS: dict[str, str | Callable[[MotorModel], Codec]] = {
    "mit": "hal.can.mit:MitCodec",
}


def register_codec(name: str, factory: str | Callable[[MotorModel], Codec]) -> None:
    """Register a codec class (or 'module:Class' path, imported on first use) under `name`."""
    _CODECS[name] = factory


def list_codecs() -> list[str]:
    """Names of all registered codecs, sorted."""
    return sorted(_CODECS)


def get_codec(name: str, model: MotorModel) -> Codec:
    """A codec instance for `model`. Raises UnknownCodecError listing the valid names."""
    try:
        factory = _CODECS[name]
    except KeyError:
        raise UnknownCodecError(f"unknown codec '{name}'; valid codecs: {', '.join(list_codecs())}") from None
    if isinstance(factory, str):
        module_name, class_name = factory.split(":")
        factory = getattr(importlib.import_module(module_name), class_name)
        _CODECS[name] = factory
    return factory(model)
