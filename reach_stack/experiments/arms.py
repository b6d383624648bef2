"""The arms a sweep runs on: a catalogue name, or a user robot config's absolute path (`robots.user_robot`).

A job's params carry the arm as given (`robot`), so worker processes resolve the same arm; job names,
tables and the policies' files use its name (`robot_label`). Catalogue arms are their own name, so their
jobs' params and names are what they are for any sweep.
"""

from __future__ import annotations

import functools

from robots.description import RobotDescription
from robots.user_robot import is_user_robot, resolve_robot


@functools.cache  # a sweep asks per job; a user arm's config and URDF are read once
def load_arm(spec: str) -> RobotDescription:
    """The arm `spec` names. Raises UnknownRobotError or RobotConfigError (robots.user_robot.resolve_robot)."""
    return resolve_robot(spec)


def robot_label(spec: str) -> str:
    """The arm's name, for job names, tables and checkpoint checks (a catalogue name is its own label)."""
    return load_arm(spec).name if is_user_robot(spec) else spec
