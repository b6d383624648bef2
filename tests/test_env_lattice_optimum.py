"""The reward decides where the optimum ends: exact DP on a small 5-degree lattice."""

import numpy as np
import pytest

from reach_stack.actions import make_action_set
from reach_stack.lattice import ActionLattice, solve
from reach_stack.rewards import get_reward
from reach_stack.targets import TargetConfig, fixed_target
from robots.catalogue import get_robot


@pytest.fixture(scope="module", params=["puma560", "rv6sl"])
def lattice_and_target(request):
    desc = get_robot(request.param)
    lattice = ActionLattice(desc, make_action_set("paper"), radius_steps=8)
    return lattice, fixed_target(desc, TargetConfig(), np.random.default_rng(0))


def test_default_reward_optimum_ends_at_the_target(lattice_and_target):
    lattice, target = lattice_and_target
    sol = solve(lattice, target, get_reward("distance"), gamma=0.95, success_threshold_m=0.02)
    assert sol.floor_distance_m < 1e-9  # the fixed target lies on the lattice
    assert sol.final_distance_m < 1e-9


def test_paper_reward_optimum_stops_short_of_the_target(lattice_and_target):
    lattice, target = lattice_and_target
    sol = solve(lattice, target, get_reward("paper"), gamma=0.95)
    # the return-maximising policy circles: it passes the target but does not end on it
    assert sol.final_distance_m > 0.02
    assert sol.floor_distance_m < 1e-9


def test_paper_reward_optimum_never_stays_at_the_target(lattice_and_target):
    lattice, target = lattice_and_target
    sol = solve(lattice, target, get_reward("paper"), gamma=0.95)
    # one large step away and two small steps back pay more than arriving: at most a pass-through
    assert int(np.sum(sol.path_distances_m < 0.02)) <= 1
    assert sol.path_distances_m[-10:].mean() > 0.03


@pytest.mark.parametrize("name", ["paper", "distance", "log-distance"])
def test_a_reward_of_arrays_is_the_reward_of_each_pair_and_of_one_pair_a_float(name):
    """`lattice.solve` rewards every transition in one call: elementwise, the values of one call per pair."""
    reward = get_reward(name)
    rng = np.random.default_rng(7)
    before, after = rng.uniform(0.0, 0.5, (40, 7)), rng.uniform(0.0, 0.5, (40, 7))
    after[0, :3] = before[0, :3]  # no change: the sign reward's zero
    together = reward(before, after, 0.05)
    assert isinstance(together, np.ndarray) and together.shape == before.shape
    one_by_one = np.array([[reward(float(a), float(b), 0.05) for a, b in zip(ra, rb, strict=True)]
                           for ra, rb in zip(before, after, strict=True)])
    assert isinstance(reward(0.3, 0.2, 0.05), float)
    np.testing.assert_array_equal(together, one_by_one)
