"""Discrete action sets: each action is a joint-angle change of the policy joints.

`paper` is the paper's six actions (+-5 deg on J1-J3). `fine` adds +-1 deg steps so that
targets off the 5 deg lattice can be reached within 2 cm. Any set can get a no-op.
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


def list_action_sets() -> list[str]:
    """Valid action-set names (each also exists with a '+noop' suffix)."""
    return sorted(ACTION_STEPS_DEG) + sorted(f"{n}+noop" for n in ACTION_STEPS_DEG)


def make_action_set(name: str, n_joints: int = 3) -> ActionSet:
    """The action set called `name` for `n_joints` policy joints.

    Raises UnknownNameError listing the valid names.
    """
    base, _, suffix = name.partition("+")
    if base not in ACTION_STEPS_DEG or suffix not in ("", "noop"):
        raise unknown("action set", name, list_action_sets())
    rows = [row for step in ACTION_STEPS_DEG[base] for row in _plus_minus(step, n_joints)]
    if suffix == "noop":
        rows.append(np.zeros(n_joints))
    return ActionSet(name=name, deltas_rad=np.stack(rows))
