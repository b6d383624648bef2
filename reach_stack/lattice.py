"""Exact solutions of the reaching task on the action lattice (dynamic programming).

With discrete joint steps the reachable poses form a lattice around home. Over a box
of lattice poses this module solves the finite-horizon MDP exactly (backward induction)
for a reward function, and rolls out the optimal policy. It shows what a reward *asks
for*: under the paper's sign reward the return-maximising policy circles the target
instead of stopping on it; under the distance-change reward it ends at the target.
It also gives the lattice floor: the best final error the action set allows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reach_stack.actions import ActionSet
from reach_stack.rewards import RewardFn
from robots.description import RobotDescription
from robots.workspace import ee_positions


@dataclass(frozen=True)
class LatticeSolution:
    """The optimal policy's rollout from home and the lattice floor. Distances in metres."""

    final_distance_m: float
    min_distance_on_path_m: float
    floor_distance_m: float
    optimal_return: float
    path_distances_m: np.ndarray


class ActionLattice:
    """Lattice poses home + k * step (k integer, |k| <= radius) and their transitions."""

    def __init__(self, desc: RobotDescription, actions: ActionSet, radius_steps: int) -> None:
        deltas = actions.deltas_rad
        step = np.min(np.abs(deltas[deltas != 0]))
        self.unit_moves = np.rint(deltas / step).astype(int)  # (n_actions, n_policy_joints)
        self.radius = radius_steps
        side = 2 * radius_steps + 1
        n_pj = deltas.shape[1]
        grid = np.stack(np.meshgrid(*[np.arange(-radius_steps, radius_steps + 1)] * n_pj, indexing="ij"), -1)
        self.k = grid.reshape(-1, n_pj)
        q = np.tile(desc.home, (self.k.shape[0], 1))
        q[:, list(desc.policy_joints)] += self.k * step
        # a move past a joint limit is clamped by the HAL, here: it leaves the pose where it is
        self.valid = np.all((q >= desc.lower) & (q <= desc.upper), axis=1)
        self.positions_m = ee_positions(desc, q)
        self.side, self.n_pj = side, n_pj
        self.next_state = self._transitions()
        self.home_index = self._index(np.zeros(n_pj, dtype=int)[None])[0]

    def _index(self, k: np.ndarray) -> np.ndarray:
        idx = np.zeros(k.shape[0], dtype=int)
        for j in range(self.n_pj):
            idx = idx * self.side + (k[:, j] + self.radius)
        return idx

    def _transitions(self) -> np.ndarray:
        nxt = np.empty((self.k.shape[0], self.unit_moves.shape[0]), dtype=int)
        own = np.arange(self.k.shape[0])
        for a, move in enumerate(self.unit_moves):
            k2 = self.k + move
            inside = np.all(np.abs(k2) <= self.radius, axis=1)
            target = np.where(inside, self._index(np.clip(k2, -self.radius, self.radius)), own)
            nxt[:, a] = np.where(self.valid[target], target, own)
        return nxt


def solve(
    lattice: ActionLattice,
    target_m: np.ndarray,
    reward: RewardFn,
    reward_scale_m: float = 0.05,
    horizon: int = 75,
    gamma: float = 1.0,
    success_threshold_m: float | None = None,
    success_bonus: float = 0.0,
) -> LatticeSolution:
    """Backward induction over `horizon` steps; `success_threshold_m` set = episodes end on success."""
    d = np.linalg.norm(lattice.positions_m - np.asarray(target_m), axis=1)
    nxt = lattice.next_state
    r = np.asarray(reward(d[:, None], d[nxt], reward_scale_m))  # every transition at once (elementwise)
    terminal = np.zeros_like(d, dtype=bool) if success_threshold_m is None else d < success_threshold_m
    r = r + success_bonus * terminal[nxt]
    values = np.zeros((horizon + 1, d.size))
    policy = np.zeros((horizon, d.size), dtype=int)
    for t in range(horizon - 1, -1, -1):
        q = r + gamma * np.where(terminal[nxt], 0.0, values[t + 1][nxt])
        # ties broken towards the lower distance after the move: prefer reaching over waiting
        q = q - 1e-9 * d[nxt]
        policy[t] = np.argmax(q, axis=1)
        values[t] = q[np.arange(d.size), policy[t]] + 1e-9 * d[nxt][np.arange(d.size), policy[t]]
    s = lattice.home_index
    path = [d[s]]
    for t in range(horizon):
        if terminal[s]:
            break
        s = nxt[s, policy[t, s]]
        path.append(d[s])
    return LatticeSolution(
        final_distance_m=float(path[-1]),
        min_distance_on_path_m=float(min(path)),
        floor_distance_m=floor_distance_m(lattice, target_m, horizon),
        optimal_return=float(values[0, lattice.home_index]),
        path_distances_m=np.asarray(path),
    )


def floor_distance_m(lattice: ActionLattice, target_m: np.ndarray, horizon: int = 75) -> float:
    """Best distance [m] to `target_m` of any lattice pose reachable from home within `horizon` moves."""
    d = np.linalg.norm(lattice.positions_m - np.asarray(target_m), axis=1)
    return float(d[_reachable_within(lattice, horizon)].min())


def _reachable_within(lattice: ActionLattice, horizon: int) -> np.ndarray:
    reach = np.zeros(lattice.k.shape[0], dtype=bool)
    reach[lattice.home_index] = True
    frontier = reach.copy()
    for _ in range(horizon):
        new = np.zeros_like(reach)
        new[lattice.next_state[frontier].ravel()] = True
        new &= ~reach
        if not new.any():
            break
        reach |= new
        frontier = new
    return reach
