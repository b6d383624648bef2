"""Pinocchio kinematics: Jacobian, IK round trips, joint limits always respected, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from robots.catalogue import get_robot
from robots.description import scaled
from robots.errors import JointVectorError
from robots.kinematics import Kinematics, TargetError, check_joint_vector
from robots.workspace import sample_joint_configurations, sample_reachable_targets

ROBOTS = ["puma560", "rv6sl"]
# Measured: 100 % of 100 targets per robot and joint set with the defaults (seeds below).
MIN_SUCCESS_RATE = 0.95


@pytest.fixture(scope="module", params=ROBOTS)
def kin(request) -> Kinematics:
    return Kinematics(get_robot(request.param))


def test_jacobian_matches_finite_differences_of_fk(kin: Kinematics) -> None:
    desc = kin.desc
    q = sample_joint_configurations(desc, 1, np.random.default_rng(5), joints=range(6), margin_rad=0.01)[0]
    jac = kin.jacobian(q)
    assert jac.shape == (6, desc.n_joints)
    eps = 1e-6
    numeric = np.column_stack([
        (kin.fk_position(q + eps * e) - kin.fk_position(q - eps * e)) / (2 * eps) for e in np.eye(6)
    ])
    np.testing.assert_allclose(jac[:3], numeric, atol=1e-7)
    # angular rows: world-aligned joint axes
    dt = 1e-6
    r0 = kin.fk_pose(q)[:3, :3]
    for j in range(desc.n_joints):
        dq = np.zeros(6)
        dq[j] = dt
        skew = (kin.fk_pose(q + dq)[:3, :3] - r0) @ r0.T / dt
        np.testing.assert_allclose(jac[3:, j], [skew[2, 1], skew[0, 2], skew[1, 0]], atol=1e-5)


@pytest.mark.parametrize("joint_set", ["all", "policy"])
def test_ik_round_trip_on_random_reachable_targets(kin: Kinematics, joint_set: str) -> None:
    desc = kin.desc
    joints = tuple(range(desc.n_joints)) if joint_set == "all" else desc.policy_joints
    rng = np.random.default_rng(2024)
    targets = sample_reachable_targets(desc, 100, rng, joints=joints)
    results = [kin.ik(t, joints=None if joint_set == "all" else joints) for t in targets]
    rate = np.mean([r.success for r in results])
    assert rate >= MIN_SUCCESS_RATE, f"IK success rate {rate:.3f}"
    for target, res in zip(targets, results, strict=True):
        reached = kin.fk_position(res.q)
        assert abs(np.linalg.norm(reached - target) - res.residual_m) < 1e-9
        if res.success:
            assert res.residual_m <= 1e-4
        if joint_set == "policy":  # joints outside the set stay at q0 = home
            others = [j for j in range(desc.n_joints) if j not in joints]
            np.testing.assert_array_equal(res.q[others], desc.home[others])


def test_ik_never_returns_angles_outside_the_limits(kin: Kinematics) -> None:
    desc = kin.desc
    rng = np.random.default_rng(99)
    reach = 1.3
    for _ in range(1000):
        target = rng.uniform([-reach, -reach, -0.6], [reach, reach, 1.6])
        q0 = rng.uniform(desc.lower, desc.upper)
        joints = None if rng.random() < 0.5 else desc.policy_joints
        res = kin.ik(target, q0=q0, joints=joints, max_iter=8, restarts=1, seed=int(rng.integers(1 << 30)))
        assert np.all(res.q >= desc.lower) and np.all(res.q <= desc.upper)
        assert np.isfinite(res.residual_m)


def test_unreachable_target_reports_the_closest_distance(kin: Kinematics) -> None:
    target = np.array([3.0, 0.0, 0.5])  # far beyond either arm
    res = kin.ik(target)
    assert not res.success
    assert res.residual_m == pytest.approx(np.linalg.norm(kin.fk_position(res.q) - target))
    assert res.residual_m > 1.5
    assert np.all(res.q >= kin.desc.lower) and np.all(res.q <= kin.desc.upper)


def test_ik_restarts_are_reproducible_from_the_seed(kin: Kinematics) -> None:
    target = np.array([2.0, 1.0, 0.0])
    a = kin.ik(target, restarts=3, max_iter=20, seed=4)
    b = kin.ik(target, restarts=3, max_iter=20, seed=4)
    np.testing.assert_array_equal(a.q, b.q)


def test_ik_on_a_scaled_arm_solves_the_scaled_kinematics() -> None:
    desc = scaled(get_robot("rv6sl"), (1.1, 0.9, 1.2, 0.8, 1.0, 1.0))
    kin = Kinematics(desc)
    targets = sample_reachable_targets(desc, 20, np.random.default_rng(1))
    assert np.mean([kin.ik(t, joints=desc.policy_joints).success for t in targets]) >= MIN_SUCCESS_RATE


@pytest.mark.parametrize(
    ("q", "match"),
    [
        (np.zeros(5), "needs 6 joint values"),
        (np.array([0, 0, np.nan, 0, 0, 0]), "finite.*joint3"),
        (np.deg2rad([0, 0, 0, 0, 0, 300]), r"joint6.*300.000 deg.*\[-266.000, 266.000\] deg"),
        (["a"] * 6, "not numeric"),
    ],
)
def test_check_joint_vector_names_the_fault(q, match: str) -> None:
    with pytest.raises(JointVectorError, match=match):
        check_joint_vector(get_robot("puma560"), q)


def test_bad_ik_inputs_raise(kin: Kinematics) -> None:
    with pytest.raises(TargetError, match="3 finite numbers"):
        kin.ik([0.1, 0.2])
    with pytest.raises(TargetError, match="3 finite numbers"):
        kin.ik([0.1, np.inf, 0.2])
    with pytest.raises(JointVectorError, match="outside its limits"):
        kin.ik([0.5, 0.0, 0.5], q0=kin.desc.upper + 0.1)
    with pytest.raises(JointVectorError, match="indices 0..5"):
        kin.ik([0.5, 0.0, 0.5], joints=[0, 7])
    with pytest.raises(JointVectorError):
        kin.fk_position(np.zeros(7))
