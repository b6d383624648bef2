"""The robots package's exception family: messages say what to do."""


class RobotError(Exception):
    """Base of every error raised by the robots package."""


class UnknownRobotError(RobotError, KeyError):
    """A robot name that is not in the registry; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class RobotConfigError(RobotError, ValueError):
    """A description, URDF or joint config that is malformed or inconsistent."""


class JointVectorError(RobotError, ValueError):
    """A joint vector of the wrong length, non-finite, or outside the limits."""
