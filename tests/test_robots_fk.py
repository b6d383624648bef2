"""DH-table FK, Pinocchio FK of the generated URDF and pybullet's link state agree (1e-6 m)."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from robots.catalogue import get_robot
from robots.description import scaled
from robots.dh import dh_ee_pose, dh_ee_position, dh_fk, dh_fk_batch
from robots.errors import JointVectorError, RobotConfigError
from robots.kinematics import Kinematics
from robots.urdf import urdf_file

TOL_M = 1e-6
N_CONFIGS = 40
VARIANTS = {
    "nominal": None,
    "uniform x1.1": 1.1,
    "per-link": (1.08, 0.93, 1.2, 0.85, 1.1, 1.3),
}


def _variant(name: str, variant: str):
    desc = get_robot(name)
    factor = VARIANTS[variant]
    return desc if factor is None else scaled(desc, factor)


def _random_q(desc, n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(desc.lower, desc.upper, size=(n, desc.n_joints))


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("name", ["puma560", "rv6sl"])
def test_dh_pinocchio_and_pybullet_agree_on_random_configurations(name: str, variant: str) -> None:
    desc = _variant(name, variant)
    kin = Kinematics(desc)
    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(urdf_file(desc)), useFixedBase=True, physicsClientId=client)
        ee_index = p.getNumJoints(body, physicsClientId=client) - 1
        assert p.getJointInfo(body, ee_index, physicsClientId=client)[12].decode() == desc.ee_frame
        for q in _random_q(desc, N_CONFIGS, seed=7):
            dh_pose = dh_ee_pose(desc, q)
            pin_pose = kin.fk_pose(q)
            for j, angle in enumerate(q):
                p.resetJointState(body, j, float(angle), physicsClientId=client)
            state = p.getLinkState(body, ee_index, computeForwardKinematics=True, physicsClientId=client)
            bullet_pos = np.array(state[4])  # URDF link frame, not the centre of mass
            bullet_rot = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            assert np.linalg.norm(pin_pose[:3, 3] - dh_pose[:3, 3]) < TOL_M
            assert np.abs(pin_pose[:3, :3] - dh_pose[:3, :3]).max() < 1e-9
            assert np.linalg.norm(bullet_pos - dh_pose[:3, 3]) < TOL_M
            assert np.abs(bullet_rot - dh_pose[:3, :3]).max() < 1e-5  # pybullet quaternion is float32-ish
    finally:
        p.disconnect(client)


@pytest.mark.parametrize("name", ["puma560", "rv6sl"])
def test_every_pinocchio_joint_frame_matches_the_dh_frame_origin(name: str) -> None:
    desc = scaled(get_robot(name), (1.05, 0.9, 1.1, 1.2, 1.0, 0.8))
    kin = Kinematics(desc)
    import pinocchio as pin

    for q in _random_q(desc, 10, seed=3):
        frames = dh_fk(desc, q)
        pin.forwardKinematics(kin.model, kin.data, q)
        for i in range(1, desc.n_joints + 1):
            # URDF link i sits at DH frame i-1 (turned about its z), so origins coincide.
            origin = kin.data.oMi[kin.model.getJointId(desc.joint_names[i - 1])].translation
            assert np.linalg.norm(origin - frames[i - 1][:3, 3]) < TOL_M


def test_uniform_scaling_scales_every_position() -> None:
    desc = get_robot("rv6sl")
    big = scaled(desc, 1.25)
    q = _random_q(desc, 20, seed=11)
    np.testing.assert_allclose(dh_fk_batch(big, q)[:, :, :3, 3], 1.25 * dh_fk_batch(desc, q)[:, :, :3, 3],
                               atol=1e-12)


def test_puma_zero_pose_matches_the_dh_table_by_hand() -> None:
    desc = get_robot("puma560")
    # q = 0 (Corke): x = a2 + a3, y = -d3 (alpha1 = +90 turns d3 to -y), z = d1 + d4.
    expected = np.array([0.4318 + 0.0203, -0.15005, 0.6718 + 0.4318])
    np.testing.assert_allclose(dh_ee_position(desc, np.zeros(6)), expected, atol=1e-12)


def test_dh_fk_returns_base_and_every_link_frame() -> None:
    desc = get_robot("rv6sl")
    frames = dh_fk(desc, desc.home)
    assert len(frames) == desc.n_joints + 1
    np.testing.assert_array_equal(frames[0], np.eye(4))
    for frame in frames:
        np.testing.assert_allclose(frame[:3, :3] @ frame[:3, :3].T, np.eye(3), atol=1e-12)


def test_dh_fk_rejects_wrong_length_and_urdf_robots(tmp_path) -> None:
    desc = get_robot("rv6sl")
    with pytest.raises(JointVectorError, match="expected 6 joint angles"):
        dh_fk(desc, np.zeros(5))
    from dataclasses import replace

    with pytest.raises(RobotConfigError, match="no DH table"):
        dh_fk(replace(desc, dh=None, urdf_path=str(tmp_path / "x.urdf")), np.zeros(6))
