"""Workspace: reach figures, random reachable targets, sensible catalogue home poses."""

from __future__ import annotations

import numpy as np
import pytest

from robots.catalogue import get_robot, list_robots
from robots.description import scaled
from robots.dh import dh_fk
from robots.errors import RobotConfigError
from robots.workspace import (
    max_horizontal_reach_m,
    sample_joint_configurations,
    sample_reachable_targets,
    wrist_centre_reach_m,
)


def test_rv6sl_wrist_centre_reach_is_the_spec_sheet_figure() -> None:
    assert wrist_centre_reach_m(get_robot("rv6sl")) == pytest.approx(0.9016, abs=1e-3)


def test_reach_matches_the_closed_form_of_each_arm() -> None:
    rv = get_robot("rv6sl").dh
    assert wrist_centre_reach_m(get_robot("rv6sl")) == pytest.approx(
        rv[0].a_m + rv[1].a_m + np.hypot(rv[2].a_m, rv[3].d_m), abs=1e-6)
    pu = get_robot("puma560").dh
    # Puma: the shoulder offset d3 stands sideways to the stretched arm a2 + |(a3, d4)|.
    assert wrist_centre_reach_m(get_robot("puma560")) == pytest.approx(
        np.hypot(pu[1].a_m + np.hypot(pu[2].a_m, pu[3].d_m), pu[2].d_m), abs=1e-6)


def test_reach_scales_with_the_links_and_respects_limits() -> None:
    desc = get_robot("rv6sl")
    assert wrist_centre_reach_m(scaled(desc, 1.2)) == pytest.approx(1.2 * 0.9016, abs=1e-3)
    # frame 1 (after J1) sits at a1 from the axis whatever the joints do
    assert max_horizontal_reach_m(desc, frame=1) == pytest.approx(desc.dh[0].a_m, abs=1e-9)
    with pytest.raises(RobotConfigError, match="frame index"):
        max_horizontal_reach_m(desc, frame=7)


def test_sampled_configurations_move_only_the_chosen_joints_within_limits() -> None:
    desc = get_robot("puma560")
    q = sample_joint_configurations(desc, 500, np.random.default_rng(0), margin_rad=0.1)
    moved = list(desc.policy_joints)
    fixed = [j for j in range(desc.n_joints) if j not in moved]
    assert np.all(q[:, moved] >= desc.lower[moved] + 0.1) and np.all(q[:, moved] <= desc.upper[moved] - 0.1)
    np.testing.assert_array_equal(q[:, fixed], np.tile(desc.home[fixed], (500, 1)))
    assert np.ptp(q[:, moved], axis=0).min() > 1.0  # really spread over the range


def test_reachable_targets_are_fk_of_sampled_configurations_and_seeded() -> None:
    desc = get_robot("rv6sl")
    a = sample_reachable_targets(desc, 50, np.random.default_rng(3), min_height_m=0.2)
    b = sample_reachable_targets(desc, 50, np.random.default_rng(3), min_height_m=0.2)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (50, 3) and np.all(a[:, 2] >= 0.2)
    q = sample_joint_configurations(desc, 5, np.random.default_rng(8))
    t = sample_reachable_targets(desc, 5, np.random.default_rng(8))
    np.testing.assert_allclose(t, [dh_fk(desc, qi)[-1][:3, 3] for qi in q], atol=1e-12)
    with pytest.raises(RobotConfigError, match="lie above"):
        sample_reachable_targets(desc, 10, np.random.default_rng(0), min_height_m=5.0, max_batches=2)


@pytest.mark.parametrize("name", list_robots())
def test_catalogue_home_pose_is_a_sensible_working_pose(name: str) -> None:
    desc = get_robot(name)
    frames = dh_fk(desc, desc.home)
    ee = frames[-1][:3, 3]
    reach = wrist_centre_reach_m(desc)
    assert ee[0] > 0.3 * reach  # in front of the base (+x)
    assert abs(ee[1]) < 0.25 * reach
    assert 0.2 < ee[2] < 1.0  # a table-top working height [m]
    margin = np.minimum(desc.home - desc.lower, desc.upper - desc.home)
    assert np.all(margin >= np.deg2rad(40))  # away from every limit
