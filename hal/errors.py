"""The HAL's exception family. Every message says what happened and what to do."""


class HalError(Exception):
    """Base of every error raised by the hal package."""


class NotConnectedError(HalError):
    """A call that needs a connected arm was made before `connect()` or after `close()`."""


class ArmNotActiveError(HalError):
    """A motion command while the arm is connected but not enabled (call `enable()`)."""


class ArmFaultError(HalError):
    """The arm is in FAULT (watchdog, bus error, drive error); call `reset_fault()`."""


class ArmStoppedError(ArmFaultError):
    """A motion command after `stop()`; the stop is latched until `reset_fault()`."""


class InvalidCommandError(HalError, ValueError):
    """A command of the wrong shape or with NaN/inf entries; the arm holds its pose."""


class CameraError(HalError):
    """Base of camera errors."""


class CameraNotFoundError(CameraError):
    """The camera device, file or URL cannot be opened."""


class CameraTimeoutError(CameraError):
    """No frame arrived within the read timeout."""


class StaleFrameError(CameraError):
    """The newest frame is older than the allowed maximum age."""


class ArmConfigError(HalError, ValueError):
    """An `ArmConfig` field is out of range or names an unknown option."""


class SettleTimeoutError(HalError):
    """`settle()` ran out of time before the arm reached its goal and came to rest."""


class ArmSpecError(HalError, ValueError):
    """An `hal.ArmSpec` that names a backend, codec or interface that does not exist, or misses what its
    backend needs (the message says what to pass)."""
