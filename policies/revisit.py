"""A greedy policy that does not go round in circles: the revisit guard.

A greedy pixel policy that misses the target usually ends in a loop: 2-3 cm from the target it
alternates between two actions that undo each other until the step limit (docs/tuning.md, session
2), because the state it returns to gives the same Q-values, hence the same choice. The guard
remembers, per state of the current episode, which actions it has taken from there; back in a state
it has left before, it takes the best-valued action not yet tried from it (the greedy one when all
were tried). A state it sees for the first time gets the greedy action, so a policy that never
loops is unchanged.

What counts as "the same state" is the caller's `key(obs)`: see `joint_key` and `frame_key`.
Call `reset()` at the start of every episode; the memory is per episode.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

import numpy as np

from policies.errors import ConfigError, NonFiniteError

QValuesFn = Callable[[Any], np.ndarray]
KeyFn = Callable[[Any], Hashable]


class RevisitGuard:
    """obs -> action: greedy on `q_values(obs)`, except in a state (by `key`) it has already left.

    `memory`: states remembered per episode (oldest forgotten first). `revised` counts the actions
    it changed since the last `reset()`, `revised_total` since it was made. Raises NonFiniteError
    for NaN/inf Q-values (as the plain greedy policy does) and ConfigError for memory < 1.
    """

    def __init__(self, q_values: QValuesFn, key: KeyFn, memory: int = 4096) -> None:
        if memory < 1:
            raise ConfigError(f"RevisitGuard memory must be >= 1 state, got {memory}")
        self.q_values, self.key, self.memory = q_values, key, memory
        self._tried: OrderedDict[Hashable, set[int]] = OrderedDict()
        self.revised = self.revised_total = 0

    def reset(self) -> None:
        """Forget every state: a new episode (another target) starts."""
        self._tried.clear()
        self.revised = 0

    def __call__(self, obs: Any) -> int:
        q = np.asarray(self.q_values(obs), dtype=np.float64)
        if q.size == 0 or not np.all(np.isfinite(q)):
            raise NonFiniteError("the policy produced NaN/inf Q-values")
        tried = self._remember(self.key(obs))
        greedy = int(q.argmax())
        # stable sort: ties keep the lower action index, like argmax
        action = next((int(a) for a in np.argsort(-q, kind="stable") if int(a) not in tried), greedy)
        if action != greedy:
            self.revised += 1
            self.revised_total += 1
        tried.add(action)
        return action

    def _remember(self, state: Hashable) -> set[int]:
        """The actions taken from `state` so far (a new, empty set for a new state)."""
        tried = self._tried.setdefault(state, set())
        self._tried.move_to_end(state)
        while len(self._tried) > self.memory:
            self._tried.popitem(last=False)
        return tried


def joint_key(resolution: np.ndarray) -> KeyFn:
    """A state key from a joint-input observation's `"joints"`, binned at `resolution` (per joint, in
    the observation's units).

    Pick a resolution below the smallest action step: poses one step apart then never share a key,
    and measurement noise (a real or mock arm settles within ~1 mrad) at most splits one pose into
    two keys, which only makes the guard act later. Raises ConfigError for a non-positive resolution.
    """
    resolution = np.asarray(resolution, dtype=np.float64)
    if resolution.size == 0 or not np.all(np.isfinite(resolution)) or np.any(resolution <= 0):
        raise ConfigError(f"joint key resolution must be positive per joint, got {resolution.tolist()}")

    def key(obs: Any) -> Hashable:
        joints = np.asarray(obs["joints"], dtype=np.float64)
        return tuple(np.floor(joints / resolution).astype(np.int64).tolist())

    return key


def frame_key(obs: Any) -> Hashable:
    """A state key from the newest camera frame, exact (a digest of its bytes).

    For pixel-only policies in simulation, where a pose and target always render the same frame.
    A noisy real camera never repeats a frame exactly, so there the guard never acts.
    """
    pixels = obs["pixels"] if isinstance(obs, dict) else obs
    return hashlib.blake2b(np.ascontiguousarray(np.asarray(pixels)[-1]).tobytes(), digest_size=16).digest()
