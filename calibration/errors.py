"""The calibration package's exception family. Every message says what happened and what to do."""


class CalibrationError(Exception):
    """Base of every error raised by the calibration package."""


class InsufficientDataError(CalibrationError, ValueError):
    """Too few or degenerate images / poses / observations; the message names how many were usable
    and why the rest were rejected."""


class BoardNotFoundError(InsufficientDataError):
    """The calibration board was found in none of the images."""


class CalibrationFileError(CalibrationError):
    """A result file that is missing, malformed, of another kind or version, or made for another
    robot or camera."""


class LocalisationError(CalibrationError, ValueError):
    """A detection that cannot be turned into a 3-D position (e.g. a ray parallel to the plane)."""
