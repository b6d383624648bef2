"""Errors of the experiment sweeps; part of the `reach_stack.errors.ReachError` family (printed as `error: ...`)."""

from __future__ import annotations

from reach_stack.errors import ReachError


class ExperimentError(ReachError):
    """A sweep that cannot start or finish: bad options, an unusable results folder, failed jobs."""


class VersionMismatchError(ExperimentError):
    """A results folder written by another version of the code (never mixed silently)."""


class RayUnavailableError(ExperimentError):
    """`--ray` without Ray installed, or a Ray cluster address that cannot be reached."""


class JobInterruptedError(ExperimentError):
    """A job's training stopped early (Ctrl-C, SIGTERM): saved, not finished; a rerun resumes it."""


class DeploymentFaultError(ExperimentError):
    """A deployed episode that kept faulting after its reruns: the job fails rather than count it."""
