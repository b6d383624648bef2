"""What decides the next move: the `Policy` protocol and the policies that compose into one.

A `Policy` maps one observation to an action index (`act`) and forgets its per-episode memory on
`reset()`; a `QPolicy` also gives the Q-values it acts on. Wrappers compose over the protocol, never
over attributes bolted onto a function:

- `QNetworkPolicy`: greedy on a Q-network (the one forward pass of acting, here and in the agent);
- `QFunctionPolicy`: greedy on any `obs -> Q-values` function;
- `policies.revisit.RevisitGuard(QPolicy, key)`: greedy, except in a state of the episode it has left before;
- `EpsilonPolicy(Policy, ...)`: a uniformly random action with probability epsilon (DQN's evaluation);
- `FunctionPolicy`: any `obs -> action` function as a memoryless policy (`as_policy`).

Policies act on a typed `policies.observation.Observation` (pixels, and joint angles where the policy's
`ObservationSpec` reads them); a network policy checks it against its network's spec.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from policies.errors import ConfigError, NonFiniteError
from policies.networks import QNetwork
from policies.observation import Observation, ObservationBatch


@runtime_checkable
class Policy(Protocol):
    """obs -> action index; `reset()` at each episode start."""

    def act(self, obs: Observation) -> int:
        """The action for `obs`."""
        ...

    def reset(self) -> None:
        """Forget the per-episode memory (a new episode starts)."""
        ...


@runtime_checkable
class QPolicy(Policy, Protocol):
    """A policy that acts on Q-values it can show."""

    def q_values(self, obs: Observation) -> np.ndarray:
        """One Q-value per action for `obs`, float, shape `(n_actions,)`."""
        ...


@runtime_checkable
class RecordsReplacedActions(Protocol):
    """A policy with memory of its own choices (the revisit guard) told when a wrapper replaced one."""

    def taken_instead(self, action: int) -> None:
        """The action last chosen was replaced by `action`, which is what the arm did."""
        ...


def network_q_values(network: QNetwork, obs: Observation | ObservationBatch,
                     memory_format: torch.memory_format = torch.contiguous_format) -> np.ndarray:
    """Q-values `(B, n_actions)` of `network` for one observation or a batch (float32, inference mode).

    Raises ObservationError for an observation that does not fit the network's spec, NonFiniteError for
    NaN/inf Q-values.
    """
    checked = network.spec.batch(obs)
    batch = torch.from_numpy(checked.pixels).contiguous(memory_format=memory_format)
    with torch.inference_mode():
        q = network(batch, joints=None if checked.joints is None else torch.from_numpy(checked.joints))
    if not torch.isfinite(q).all():
        raise NonFiniteError("the policy network produced NaN/inf Q-values; reload the last good checkpoint")
    return q.numpy()


class QNetworkPolicy:
    """Greedy on a Q-network: `act` is the argmax of `q_values` (ties: the lowest index). It reads
    observations of the network's spec (`network.spec`)."""

    def __init__(self, network: QNetwork, memory_format: torch.memory_format = torch.contiguous_format) -> None:
        self.network, self.memory_format = network, memory_format

    def q_values(self, obs: Observation) -> np.ndarray:
        """`(n_actions,)` Q-values. Raises ObservationError, NonFiniteError (see network_q_values)."""
        return network_q_values(self.network, obs, self.memory_format)[0]

    def act(self, obs: Observation) -> int:
        """The greedy action."""
        return int(self.q_values(obs).argmax())

    def reset(self) -> None:
        """Nothing to forget."""


class QFunctionPolicy:
    """Greedy on `q_values(obs) -> (n_actions,)`. Raises NonFiniteError for NaN/inf Q-values."""

    def __init__(self, q_values: Callable[[Observation], np.ndarray]) -> None:
        self._q_values = q_values

    def q_values(self, obs: Observation) -> np.ndarray:
        """The function's Q-values, checked finite."""
        q = np.asarray(self._q_values(obs), dtype=np.float64)
        if q.size == 0 or not np.all(np.isfinite(q)):
            raise NonFiniteError("the policy produced NaN/inf Q-values")
        return q

    def act(self, obs: Observation) -> int:
        """The greedy action."""
        return int(self.q_values(obs).argmax())

    def reset(self) -> None:
        """Nothing to forget."""


class FunctionPolicy:
    """Any `obs -> action` function as a policy without per-episode memory."""

    def __init__(self, choose: Callable[[Observation], int]) -> None:
        self._choose = choose

    def act(self, obs: Observation) -> int:
        """The function's action."""
        return int(self._choose(obs))

    def reset(self) -> None:
        """Nothing to forget."""


def as_policy(policy: Policy | Callable[[Observation], int]) -> Policy:
    """`policy` itself when it is a Policy, else the function wrapped as one (FunctionPolicy)."""
    return policy if isinstance(policy, Policy) else FunctionPolicy(policy)


class EpsilonPolicy:
    """`inner`, replaced by a uniformly random action with probability `epsilon` each step.

    The DQN evaluation protocol (Mnih et al. 2015 evaluate at epsilon = 0.05): an occasional random step
    breaks the two-action oscillations a greedy pixel policy can fall into near the target. `inner` acts
    every step (a NaN network still stops the episode); an inner policy that remembers its choices (the
    revisit guard) is told which action was taken instead. Raises ConfigError for epsilon outside [0, 1]
    or n_actions < 1.
    """

    def __init__(self, inner: Policy, n_actions: int, epsilon: float, seed: int = 0) -> None:
        if not 0.0 <= epsilon <= 1.0 or n_actions < 1:
            raise ConfigError(f"epsilon must be in [0, 1] and n_actions >= 1, got {epsilon}, {n_actions}")
        self.inner, self.n_actions, self.epsilon = inner, n_actions, epsilon
        self._rng = np.random.default_rng(seed)

    def act(self, obs: Observation) -> int:
        """The inner action, or with probability epsilon a random one."""
        action = self.inner.act(obs)
        if self._rng.random() >= self.epsilon:
            return action
        random_action = int(self._rng.integers(self.n_actions))
        if isinstance(self.inner, RecordsReplacedActions):
            self.inner.taken_instead(random_action)
        return random_action

    def reset(self) -> None:
        """Reset the inner policy (the random stream runs on across episodes)."""
        self.inner.reset()
