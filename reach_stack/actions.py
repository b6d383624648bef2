"""Discrete action sets: each action is a joint-angle change of the policy joints.

`paper` is the paper's six actions (+-5 deg on J1-J3). `fine` adds +-1 deg steps so that
targets off the 5 deg lattice can be reached within 2 cm. Any set can get a no-op (`+noop`) and a
`stop` action (`+stop`, the last index): the policy declares that it has arrived, the arm holds and the
episode ends (`reach_stack.env.ReachEnv`). Suffixes come in that order: `fine+noop+stop`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reach_stack.errors import unknown


@dataclass(frozen=True)
class ActionSet:
    """`deltas_rad[i]` is the change of the policy joints for action i, shape (n_actions, n_joints)."""

    name: str
    deltas_rad: np.ndarray
    stop_index: int | None = None  # the `stop` action's index (no motion; it ends the episode), None: no stop

    @property
    def has_stop(self) -> bool:
        """Whether the policy can declare arrival (the set has a `stop` action)."""
        return self.stop_index is not None

    @property
    def n_actions(self) -> int:
        """Number of discrete actions."""
        return int(self.deltas_rad.shape[0])


def _plus_minus(step_deg: float, n_joints: int) -> list[np.ndarray]:
    rows = []
    for j in range(n_joints):
        for sign in (1.0, -1.0):
            row = np.zeros(n_joints)
            row[j] = sign * np.deg2rad(step_deg)
            rows.append(row)
    return rows


ACTION_STEPS_DEG: dict[str, tuple[float, ...]] = {
    "paper": (5.0,),
    "fine": (5.0, 1.0),
}


SUFFIXES: tuple[tuple[str, ...], ...] = ((), ("noop",), ("stop",), ("noop", "stop"))
"""The suffix combinations an action-set name may carry after its base name, in this order."""


def list_action_sets() -> list[str]:
    """Valid action-set names: each base name, alone and with '+noop', '+stop' or '+noop+stop'."""
    return sorted("+".join((base, *suffix)) for base in ACTION_STEPS_DEG for suffix in SUFFIXES)


def with_stop(name: str) -> str:
    """`name` with the `stop` action added (unchanged when it has one already)."""
    return name if name.endswith("+stop") else f"{name}+stop"


def make_action_set(name: str, n_joints: int = 3) -> ActionSet:
    """The action set called `name` for `n_joints` policy joints.

    Raises UnknownNameError listing the valid names.
    """
    base, *suffix = name.split("+")
    if base not in ACTION_STEPS_DEG or tuple(suffix) not in SUFFIXES:
        raise unknown("action set", name, list_action_sets())
    rows = [row for step in ACTION_STEPS_DEG[base] for row in _plus_minus(step, n_joints)]
    if "noop" in suffix:
        rows.append(np.zeros(n_joints))
    stop_index = None
    if "stop" in suffix:
        stop_index = len(rows)
        rows.append(np.zeros(n_joints))  # the arm holds where it is
    return ActionSet(name=name, deltas_rad=np.stack(rows), stop_index=stop_index)
