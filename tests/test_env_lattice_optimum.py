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
