"""What a decision hands to the episode loop: a typed `Command`, and the `Commander` seam that returns one.

A decision never moves the arm. It reads the arm through `ArmView` (status, goal, measured state: nothing
that sends) and returns a `Command`; the episode loop (`reach_stack.rollout`) applies it through the one
`hal.Arm` front (`reach_stack.env.ReachEnv.apply`). A command is one of:

- `Command.act(i)`: a discrete action index of the policy's action set (its stop included);
- `Command.joint_delta(delta_rad, done=...)`: a joint delta [rad] (one value per joint), e.g. the IK
  fallback's step; `done` says the commander's reach ends with it;
- `Command.hold(reason)`: nothing is sent this tick, the arm keeps its setpoint; `reason` says why.

A plain `policies.policy.Policy` becomes a commander through `as_commander` (`PolicyCommander`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from hal.arm import ArmConfig
from hal.errors import CameraError
from hal.types import ArmState, ArmStatus
from policies.errors import ConfigError
from policies.observation import Observation
from policies.policy import Policy
from robots.description import RobotDescription


class CommandKind(enum.Enum):
    """What a command asks of the arm."""

    ACTION = "action"
    JOINT_DELTA = "joint delta"
    HOLD = "hold"


@dataclass(frozen=True)
class Command:
    """One tick's command. Build it with `act`, `joint_delta` or `hold`.

    kind: which of the three. action: the action index (ACTION). delta_rad: the joint delta [rad], one
    value per joint (JOINT_DELTA). reason: why the tick holds (HOLD). done: the commander declares its reach
    finished with this command (the episode ends on it). source: who decided ("policy", "fallback").
    """

    kind: CommandKind
    action: int | None = None
    delta_rad: np.ndarray | None = None
    reason: str | None = None
    done: bool = False
    source: str = "policy"

    def __post_init__(self) -> None:
        if (self.kind is CommandKind.ACTION) != (self.action is not None):
            raise ConfigError(f"a {self.kind.value} command takes an action index exactly when it is an action")
        if (self.kind is CommandKind.JOINT_DELTA) != (self.delta_rad is not None):
            raise ConfigError(f"a {self.kind.value} command takes a joint delta exactly when it is a joint delta")

    @classmethod
    def act(cls, action: int, source: str = "policy") -> Command:
        """The discrete action `action` of the policy's action set."""
        return cls(CommandKind.ACTION, action=int(action), source=source)

    @classmethod
    def joint_delta(cls, delta_rad: np.ndarray, done: bool = False, source: str = "fallback") -> Command:
        """Move the goal by `delta_rad` [rad] (one value per joint; the arm caps and clamps it)."""
        return cls(CommandKind.JOINT_DELTA, delta_rad=np.asarray(delta_rad, dtype=np.float64).copy(), done=done,
                   source=source)

    @classmethod
    def hold(cls, reason: str, source: str = "policy") -> Command:
        """Send nothing this tick, because `reason`."""
        return cls(CommandKind.HOLD, reason=reason, source=source)

    @property
    def holds(self) -> bool:
        """Whether nothing is sent this tick."""
        return self.kind is CommandKind.HOLD


class ArmView(Protocol):
    """What a decision reads of a `hal.Arm`: status, goal and measured state, never a command method."""

    description: RobotDescription
    config: ArmConfig
    status: ArmStatus
    fault_reason: str | None

    @property
    def n_joints(self) -> int:
        """Number of joints."""
        ...

    @property
    def goal_rad(self) -> np.ndarray:
        """The current joint goal [rad]."""
        ...

    def read_state(self) -> ArmState:
        """Measured positions [rad], velocities [rad/s], timestamp [s]."""
        ...


Seen = Observation | CameraError
"""What a commander sees each tick: the observation, or the CameraError the camera raised instead."""


@runtime_checkable
class Commander(Protocol):
    """(what the camera gave, the arm, the target) -> the tick's Command; `reset()` at each episode start."""

    def command(self, seen: Seen, arm: ArmView, target_m: np.ndarray | None) -> Command:
        """The command for this tick. `target_m`: the world's target estimate [m], None when unknown."""
        ...

    def reset(self) -> None:
        """Forget the per-episode memory (a new episode starts)."""
        ...


class PolicyCommander:
    """A `Policy` as a commander: its action each tick. A camera failure is not an observation: it is raised
    (hal CameraError), and the episode loop ends the episode on it."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy

    def command(self, seen: Seen, arm: ArmView, target_m: np.ndarray | None) -> Command:
        """`Command.act(policy.act(seen))`. Raises the CameraError `seen` is, and what the policy raises."""
        if isinstance(seen, CameraError):
            raise seen
        return Command.act(self.policy.act(seen))

    def reset(self) -> None:
        """Reset the policy."""
        self.policy.reset()


def as_commander(decider: Policy | Commander) -> Commander:
    """`decider` itself when it is a Commander, else the policy wrapped (PolicyCommander)."""
    return decider if isinstance(decider, Commander) else PolicyCommander(decider)
