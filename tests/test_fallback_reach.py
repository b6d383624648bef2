"""The IK/FK fallback reaches targets on SimArm through the hal.Arm front; calibrated vs nominal model."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.kinematic import KinematicConfig, calibrated_description, identify_link_scales
from hal.arm import ArmConfig
from hal.sim.arm import SimArm
from policies.fallback import FallbackConfig, IKFallback
from reach_stack.targets import TargetConfig, random_target
from reach_stack.world import SimWorld
from robots.catalogue import get_robot
from robots.description import scaled
from robots.workspace import sample_joint_configurations

TOL_M = 0.01


@pytest.fixture
def puma_arm():
    arm = SimArm(get_robot("puma560"), ArmConfig(motion="direct"))
    with arm:
        yield arm


@pytest.mark.parametrize("seed", [41, 42, 43])
def test_fallback_reaches_random_targets_in_capped_steps(puma_arm, seed):
    desc = puma_arm.description
    target = random_target(desc, TargetConfig(), np.random.default_rng(seed))
    world = SimWorld(puma_arm.scene, puma_arm, puma_arm.teleport)
    world.place_target(target)
    fallback = IKFallback(desc)
    steps = []
    for _ in range(100):
        step = fallback.step(puma_arm, target)
        steps.append(step)
        if step.done:
            break
    assert steps[-1].done and steps[-1].success
    assert world.true_distance_m() < TOL_M  # the sim's own measure, not the model's
    assert len(steps) > 1  # a real move: more than one capped step
    assert max(np.max(np.abs(s.applied_rad)) for s in steps) <= puma_arm.config.max_step_rad + 1e-12
    assert steps[-1].residual_m < FallbackConfig().ik_tolerance_m * 1.01


def test_calibrated_model_reaches_where_the_nominal_one_misses():
    nominal = get_robot("puma560")
    real = scaled(nominal, 1.12)  # the "real" arm is 12 % longer than its model
    rng = np.random.default_rng(44)
    arm = SimArm(real, ArmConfig(motion="direct"))
    with arm:
        # observe the real arm's flange (1 mm noise) at 20 poses, identify the links
        q = sample_joint_configurations(nominal, 20, rng, joints=range(6), margin_rad=0.1)
        observed = []
        for qi in q:
            arm.teleport(qi)
            observed.append(arm.ee_position() + rng.normal(0, 0.001, 3))
        calib = identify_link_scales(nominal, q, np.array(observed), KinematicConfig(mode="global"))
        model = calibrated_description(nominal, calib)
        target = random_target(real, TargetConfig(), rng)
        world = SimWorld(arm.scene, arm, arm.teleport)
        world.place_target(target)
        distances = {}
        for name, desc in (("nominal", nominal), ("calibrated", model)):
            arm.teleport(real.home)
            IKFallback(desc).reach(arm, target)
            distances[name] = world.true_distance_m()
    assert distances["calibrated"] < TOL_M < distances["nominal"]
