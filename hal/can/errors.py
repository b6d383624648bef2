"""Errors of the CAN backend, all in the HAL family (`hal.errors.HalError`)."""

from __future__ import annotations

from hal.errors import HalError


class CanError(HalError):
    """Base of every error raised by hal.can."""


class FrameError(CanError, ValueError):
    """A CAN payload that is not a valid frame of the codec (wrong length, id, code).

    The only exception a codec's `decode_feedback` raises on arbitrary bytes.
    """


class UnknownCodecError(CanError, KeyError):
    """A codec name not in the registry; the message lists the known codecs."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class MotorModelError(CanError, ValueError):
    """An unknown motor model or a model with invalid value ranges."""


class CalibrationFileError(CanError, ValueError):
    """A joint-map calibration file that is missing, unreadable or fails validation."""


class CanBusError(CanError):
    """The CAN bus cannot be opened (unknown interface or channel, driver missing)."""


class MotorNotAnsweringError(CanError):
    """A motor sent no feedback within the connect timeout; the message names its id."""


class CanConfigError(CanError, ValueError):
    """An invalid CanArmConfig value; the message names the field and its valid values."""


class MotorModeError(CanError):
    """A motor is in another control mode than the one the arm drives it in (or cannot say, when required).

    The message names the motor id, the joint, the mode read and how to switch it.
    """


class UnknownProberError(CanError, KeyError):
    """A prober name not in the registry (hal.can.scan); the message lists the known probers."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""
