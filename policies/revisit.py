"""A greedy policy that does not go round in circles: the revisit guard.

A greedy pixel policy that misses the target usually ends in a loop: 2-3 cm from the target it
alternates between two actions that undo each other until the step limit (docs/tuning.md,
"Failure analysis"), because the state it returns to gives the same Q-values, hence the same choice. The guard
remembers, per state of the current episode, which actions it has taken from there; back in a state
it has left before, it takes the best-valued action not yet tried from it (the greedy one when all
were tried). A state it sees for the first time gets the greedy action, so a policy that never
loops is unchanged.

What counts as "the same state" is the caller's `key(obs)`: see `JointKey` and `frame_key`.
Call `reset()` at the start of every episode; the memory is per episode.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Protocol

import numpy as np

from policies.errors import ConfigError, NonFiniteError, ObservationError
from policies.observation import Observation
from policies.policy import QFunctionPolicy, QPolicy

QValuesFn = Callable[[Observation], np.ndarray]


class StateKey(Protocol):
    """What counts as "the same state" within an episode: obs -> a hashable key; `reset()` per episode."""

    def __call__(self, obs: Observation) -> Hashable:
        """The state key of `obs`."""
        ...

    def reset(self) -> None:
        """A new episode starts."""
        ...


class RevisitGuard:
    """A `policies.policy.QPolicy`: greedy on `inner`'s Q-values, except in a state (by `key`) it has
    already left.

    `inner`: a QPolicy, or a plain `obs -> Q-values` function. `memory`: states remembered per episode
    (oldest forgotten first). `revised` counts the actions it changed since the last `reset()`,
    `revised_total` since it was made. Raises NonFiniteError for NaN/inf Q-values (as the plain greedy
    policy does) and ConfigError for memory < 1.
    """

    def __init__(self, inner: QPolicy | QValuesFn, key: StateKey, memory: int = 4096) -> None:
        if memory < 1:
            raise ConfigError(f"RevisitGuard memory must be >= 1 state, got {memory}")
        self.inner: QPolicy = inner if isinstance(inner, QPolicy) else QFunctionPolicy(inner)
        self.key, self.memory = key, memory
        self._tried: OrderedDict[Hashable, set[int]] = OrderedDict()
        self.revised = self.revised_total = 0
        # the last choice: (its state's tried set, the action, whether it was new there, whether revised)
        self._last: tuple[set[int], int, bool, bool] | None = None

    def reset(self) -> None:
        """Forget every state: a new episode (another target) starts."""
        self._tried.clear()
        self.revised = 0
        self._last = None
        self.key.reset()
        self.inner.reset()

    def q_values(self, obs: Observation) -> np.ndarray:
        """The inner policy's Q-values (what the guard ranks)."""
        return self.inner.q_values(obs)

    def taken_instead(self, action: int) -> None:
        """The action last chosen was replaced (e.g. by epsilon exploration): record `action` as the one
        taken from that state, so that a later visit may still take the chosen one."""
        if self._last is None:
            return
        tried, chosen, was_new, was_revised = self._last
        if was_new:
            tried.discard(chosen)
        tried.add(int(action))
        if was_revised:
            self.revised -= 1
            self.revised_total -= 1
        self._last = None

    def act(self, obs: Observation) -> int:
        """The greedy action, or in a state left before the best one not yet taken from there."""
        q = np.asarray(self.inner.q_values(obs), dtype=np.float64)
        if q.size == 0 or not np.all(np.isfinite(q)):
            raise NonFiniteError("the policy produced NaN/inf Q-values")
        tried = self._remember(self.key(obs))
        greedy = int(q.argmax())
        # stable sort: ties keep the lower action index, like argmax
        action = next((int(a) for a in np.argsort(-q, kind="stable") if int(a) not in tried), greedy)
        if action != greedy:
            self.revised += 1
            self.revised_total += 1
        self._last = (tried, action, action not in tried, action != greedy)
        tried.add(action)
        return action

    def _remember(self, state: Hashable) -> set[int]:
        """The actions taken from `state` so far (a new, empty set for a new state)."""
        tried = self._tried.setdefault(state, set())
        self._tried.move_to_end(state)
        while len(self._tried) > self.memory:
            self._tried.popitem(last=False)
        return tried


class JointKey:
    """A state key from an observation's `joints`: the pose in action steps from the episode's
    first observation, rounded, `(k1, k2, ...)`.

    Discrete joint-step actions move the commanded pose on a lattice of `step` (per joint, in the
    observation's units) around the start pose, so every visited pose is a whole number of steps from it.
    Rounding there tolerates measurement noise of up to half a step (a real or mock arm settles within
    ~1 mrad, a 1-degree step is 17 mrad) while poses one step apart never share a key. A pose held at a
    joint limit rounds to the lattice pose nearest it, so repeating a clamped action is a revisit too.
    `reset()` forgets the start pose (RevisitGuard.reset calls it). Raises ConfigError for a
    non-positive step, ObservationError (on a call) for an observation without joints.
    """

    def __init__(self, step: np.ndarray) -> None:
        step = np.asarray(step, dtype=np.float64)
        if step.size == 0 or not np.all(np.isfinite(step)) or np.any(step <= 0):
            raise ConfigError(f"joint key step must be positive per joint, got {step.tolist()}")
        self.step = step
        self._origin: np.ndarray | None = None

    def reset(self) -> None:
        """A new episode: the next observation is the new start pose."""
        self._origin = None

    def __call__(self, obs: Observation) -> Hashable:
        if obs.joints is None:
            raise ObservationError("the joint key reads the observation's joint angles, but it has pixels only: "
                                   "key a pixel-only policy by its frames (frame_key)")
        joints = np.asarray(obs.joints, dtype=np.float64)
        if self._origin is None:
            self._origin = joints.copy()
        return tuple(np.round((joints - self._origin) / self.step).astype(np.int64).tolist())


class FrameKey:
    """A state key from the newest camera frame, exact (a digest of its bytes).

    For pixel-only policies in simulation, where a pose and target always render the same frame.
    A noisy real camera never repeats a frame exactly, so there the guard never acts.
    """

    def reset(self) -> None:
        """Nothing to forget: a frame's key does not depend on the episode."""

    def __call__(self, obs: Observation) -> Hashable:
        return hashlib.blake2b(np.ascontiguousarray(np.asarray(obs.pixels)[-1]).tobytes(), digest_size=16).digest()


frame_key = FrameKey()
