"""The application layer's exception family; messages say what to do."""


class ReachError(Exception):
    """Base of errors raised by reach_stack (env options, runs, CLI input)."""


class UnknownNameError(ReachError, ValueError):
    """A name (action set, reward, target mode, ...) not in its registry; lists the valid ones."""


def unknown(kind: str, name: str, valid: list[str]) -> UnknownNameError:
    """The error for an unknown registry entry, naming the valid choices."""
    return UnknownNameError(f"unknown {kind} '{name}'; valid: {', '.join(sorted(valid))}")
