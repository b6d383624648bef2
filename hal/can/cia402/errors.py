"""Errors of the CiA 402 backend; each names the node, object or file and what to do."""

from __future__ import annotations

from hal.can.errors import CanConfigError, CanError
from hal.errors import ArmFaultError


class EdsError(CanConfigError):
    """An EDS (object dictionary) file that is missing, unreadable, or does not describe a CiA 402 CSP drive."""


class SdoAbortError(CanError):
    """A drive aborted an SDO transfer. `code` is the CANopen abort code, `meaning` its text (CiA 301)."""

    def __init__(self, message: str, node_id: int, index: int, subindex: int, code: int, meaning: str) -> None:
        super().__init__(message)
        self.node_id, self.index, self.subindex, self.code, self.meaning = node_id, index, subindex, code, meaning


class DriveStateError(CanError):
    """A drive that does not reach the NMT or CiA 402 state asked for (e.g. stays pre-operational)."""


class DriveFaultError(ArmFaultError, CanError):
    """A drive reports a fault (statusword fault bit, EMCY) that a fault reset does not clear."""
