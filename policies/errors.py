"""The policies package's exception family. Every message says what happened and what to do."""


class PolicyError(Exception):
    """Base of every error raised by the policies package."""


class _NamedLookupError(PolicyError, KeyError):
    """A name missing from a registry; the message lists the valid names."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class UnknownNetworkError(_NamedLookupError):
    """A network name that is not in the registry (see `list_networks()`)."""


class UnknownPresetError(_NamedLookupError):
    """A preset name that is not in the registry (see `list_presets()`)."""


class ConfigError(PolicyError, ValueError):
    """An agent or buffer setting out of its valid range; the message names the field."""


class ObservationError(PolicyError, ValueError):
    """A camera frame or stacked observation of the wrong dtype, shape or size."""


class ReplayError(PolicyError, ValueError):
    """Bad data for the replay buffer, or sampling from a buffer without enough transitions."""


class NonFiniteError(PolicyError, FloatingPointError):
    """A NaN/inf loss or Q-value: training must stop; the last good checkpoint stays valid."""


class CheckpointError(PolicyError):
    """A checkpoint that cannot be used: truncated, altered, foreign, or for another setup."""
