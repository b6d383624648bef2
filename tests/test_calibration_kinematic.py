"""Kinematic calibration: link scale factors from noisy observed end-effector positions."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import CalibrationError, InsufficientDataError
from calibration.kinematic import KinematicConfig, calibrated_description, identify_link_scales
from robots.catalogue import get_robot
from robots.description import scaled
from robots.dh import dh_fk_batch
from robots.workspace import sample_joint_configurations

NOISE_M = 0.001
TOLERANCE_REL = 0.005  # the 0.5 %


def _observations(desc, true_factors, n_poses, rng, tool_offset=(0.0, 0.0, 0.0)):
    q = sample_joint_configurations(desc, n_poses, rng, joints=range(desc.n_joints), margin_rad=0.1)
    frames = dh_fk_batch(scaled(desc, true_factors), q)[:, -1]
    points = (frames @ np.append(tool_offset, 1.0))[:, :3]
    return q, points + rng.normal(0.0, NOISE_M, points.shape)


@pytest.mark.parametrize("seed", [1001, 1002, 1003, 1004, 1005])
def test_per_row_factors_recovered_within_half_percent_from_20_poses(seed):
    desc = get_robot("puma560")
    rng = np.random.default_rng(seed)
    truth = rng.uniform(1.05, 1.20, desc.n_joints)
    q, observed = _observations(desc, truth, 20, rng)
    calib = identify_link_scales(desc, q, observed)
    rows = [0, 1, 2, 3]  # the Puma's rows with a length; rows 5, 6 are pure wrist rotations
    assert np.all(np.abs(np.asarray(calib.factors)[rows] / truth[rows] - 1) < TOLERANCE_REL)
    assert calib.factors[4] == calib.factors[5] == 1.0 and calib.std[4] == 0.0
    assert calib.rms_residual_m < 3 * NOISE_M * np.sqrt(3)


@pytest.mark.parametrize(("robot", "seed"), [("puma560", 2001), ("rv6sl", 2002), ("rv6sl", 2003)])
def test_global_factor_recovered_and_calibrated_model_matches_the_true_arm(robot, seed):
    desc = get_robot(robot)
    rng = np.random.default_rng(seed)
    truth = float(rng.uniform(1.05, 1.20))
    q, observed = _observations(desc, truth, 20, rng)
    calib = identify_link_scales(desc, q, observed, KinematicConfig(mode="global"))
    assert abs(calib.factors[0] / truth - 1) < TOLERANCE_REL
    model = calibrated_description(desc, calib)
    q_test = sample_joint_configurations(desc, 50, rng, joints=range(6))
    err_cal = np.linalg.norm(dh_fk_batch(model, q_test)[:, -1, :3, 3] - dh_fk_batch(scaled(desc, truth), q_test)
                             [:, -1, :3, 3], axis=1)
    err_nom = np.linalg.norm(dh_fk_batch(desc, q_test)[:, -1, :3, 3] - dh_fk_batch(scaled(desc, truth), q_test)
                             [:, -1, :3, 3], axis=1)
    assert err_cal.max() < 0.005 < err_nom.max()


def test_rv6sl_per_row_with_a_marker_offset(seed=3001):
    desc = get_robot("rv6sl")
    rng = np.random.default_rng(seed)
    truth = rng.uniform(1.05, 1.20, desc.n_joints)
    offset = (0.0, 0.0, 0.08)
    q, observed = _observations(desc, truth, 30, rng, offset)
    calib = identify_link_scales(desc, q, observed, tool_offset_m=offset)
    est = np.asarray(calib.factors)
    rows = np.asarray(calib.std) > 0
    assert np.all(np.abs(est[rows] / truth[rows] - 1) < TOLERANCE_REL)


def test_identical_poses_are_degenerate():
    desc = get_robot("puma560")
    q = np.tile(desc.home, (20, 1))
    observed = dh_fk_batch(desc, q)[:, -1, :3, 3]
    with pytest.raises(InsufficientDataError, match="cannot separate the link lengths"):
        identify_link_scales(desc, q, observed)


def test_too_few_or_non_finite_poses_are_counted():
    desc = get_robot("puma560")
    rng = np.random.default_rng(4)
    q, observed = _observations(desc, 1.1, 9, rng)
    observed[2] = np.nan
    with pytest.raises(InsufficientDataError, match=r"only 8 of 9 poses usable \(1 with NaN/inf\), 10 needed"):
        identify_link_scales(desc, q, observed, KinematicConfig(min_poses=10))


def test_calibration_for_another_robot_is_refused():
    desc = get_robot("puma560")
    rng = np.random.default_rng(5)
    calib = identify_link_scales(desc, *_observations(desc, 1.1, 20, rng))
    with pytest.raises(CalibrationError, match="is for robot 'puma560'"):
        calibrated_description(get_robot("rv6sl"), calib)
