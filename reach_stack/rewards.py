"""Reward functions of the reaching task, by name.

- `paper`: +1 when the distance to the target fell, -1 when it rose (0 when unchanged).
  Exploitable: one large step away and two small steps back earn a net +1, so its
  return-maximising policy circles the target (see `reach_stack.lattice`).
- `distance` (default): r = clip((d_prev - d) / scale, -1, 1). Its undiscounted return
  telescopes to the distance gained, so the optimum ends at the target.
- `log-distance`: r = clip(log((d_prev + f) / (d + f)), -1, 1), f = 2 mm. Nearly scale-free: halving
  the distance earns 0.69 from 40 cm, 0.61 from 2 cm and 0.54 from 1 cm, so the last millimetres of a
  precise reach count nearly as much as the first decimetres (the `distance` reward pays 1.0, 0.2 and
  0.1 for those). `scale` is not used.
A success bonus is added by the env when configured, for any reward.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from reach_stack.errors import unknown

Distance = float | np.ndarray

RewardFn = Callable[[Distance, Distance, float], Distance]
"""(previous distance [m], new distance [m], scale [m]) -> reward: a float for float distances, elementwise
for arrays of them (`reach_stack.lattice.solve` rewards every transition of a lattice in one call)."""


def _reward(value: np.ndarray | np.floating) -> Distance:
    """A reward computed with numpy: a float for one transition, a float array for arrays of them."""
    return float(value) if np.ndim(value) == 0 else np.asarray(value, dtype=np.float64)


def sign_reward(d_prev_m: Distance, d_m: Distance, scale_m: float) -> Distance:
    """The paper's +1/-1 reward on the sign of the distance change."""
    return _reward(np.sign(d_prev_m - d_m))


def distance_change_reward(d_prev_m: Distance, d_m: Distance, scale_m: float) -> Distance:
    """Distance gained in units of `scale_m`, clipped to [-1, 1]."""
    return _reward(np.clip((d_prev_m - d_m) / scale_m, -1.0, 1.0))


LOG_FLOOR_M = 0.002
"""Added to both distances of the log reward [m]: keeps it finite at the target."""


def log_distance_reward(d_prev_m: Distance, d_m: Distance, scale_m: float) -> Distance:
    """Log-ratio of the distances (each plus LOG_FLOOR_M), clipped to [-1, 1]; `scale_m` is ignored."""
    return _reward(np.clip(np.log((d_prev_m + LOG_FLOOR_M) / (d_m + LOG_FLOOR_M)), -1.0, 1.0))


REWARDS: dict[str, RewardFn] = {"paper": sign_reward, "distance": distance_change_reward,
                                "log-distance": log_distance_reward}


def get_reward(name: str) -> RewardFn:
    """The reward function called `name`; raises UnknownNameError listing the valid ones."""
    try:
        return REWARDS[name]
    except KeyError:
        raise unknown("reward", name, list(REWARDS)) from None
