"""The catalogue and descriptions: registry, source values, scaling and validation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from robots.catalogue import get_robot, list_robots, register_robot
from robots.description import scaled
from robots.errors import RobotConfigError, UnknownRobotError


def test_registry_lists_and_builds_the_catalogue() -> None:
    assert {"puma560", "rv6sl"} <= set(list_robots())
    assert get_robot("rv6sl").name == "rv6sl"
    with pytest.raises(UnknownRobotError, match="known robots: .*puma560.*rv6sl"):
        get_robot("kuka")


def test_registering_a_factory_makes_it_resolvable() -> None:
    register_robot("rv6sl_long", lambda: replace(scaled(get_robot("rv6sl"), 1.1), name="rv6sl_long"))
    try:
        assert get_robot("rv6sl_long").dh[1].a_m == pytest.approx(0.38 * 1.1)
    finally:
        from robots import catalogue

        catalogue._REGISTRY.pop("rv6sl_long")


def test_catalogue_values_are_the_sources() -> None:
    rv = get_robot("rv6sl")
    assert [r.d_m for r in rv.dh] == [0.35, 0.0, 0.0, 0.425, 0.0, 0.085]
    assert [r.a_m for r in rv.dh] == [0.085, 0.38, 0.10, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(np.rad2deg([r.theta_offset_rad for r in rv.dh]), [0, -90, -90, 0, 180, 0])
    np.testing.assert_allclose(np.rad2deg(rv.max_velocity), [250, 267, 267, 352, 450, 660])
    pu = get_robot("puma560")
    np.testing.assert_allclose(np.rad2deg([r.alpha_rad for r in pu.dh]), [90, 0, -90, 90, -90, 0])
    np.testing.assert_allclose(np.rad2deg(pu.upper), [160, 225, 45, 170, 100, 266])


def test_scaled_per_link_and_errors() -> None:
    rv = get_robot("rv6sl")
    s = scaled(rv, (1, 2, 1, 1, 1, 1))
    assert s.dh[1].a_m == pytest.approx(0.76) and s.dh[3].d_m == pytest.approx(0.425)
    assert scaled(s, 1.5).link_scale == pytest.approx((1.5, 3.0, 1.5, 1.5, 1.5, 1.5))
    assert "links x" in s.label
    with pytest.raises(RobotConfigError, match="1 or 6 factors"):
        scaled(rv, (1.0, 2.0))
    with pytest.raises(RobotConfigError, match="finite and positive"):
        scaled(rv, -1.0)


def test_description_rejects_inconsistent_fields() -> None:
    rv = get_robot("rv6sl")
    with pytest.raises(RobotConfigError, match="lower_rad has 5 values"):
        replace(rv, lower_rad=rv.lower_rad[:5])
    with pytest.raises(RobotConfigError, match="home pose"):
        replace(rv, home_rad=tuple(rv.upper + 0.1))
    with pytest.raises(RobotConfigError, match="policy_joints"):
        replace(rv, policy_joints=(0, 9))
