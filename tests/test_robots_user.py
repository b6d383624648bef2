"""A user's own arm: URDF + config round trip, overrides, and malformed input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from robots.catalogue import get_robot
from robots.dh import dh_ee_position
from robots.errors import RobotConfigError, UnknownRobotError
from robots.kinematics import Kinematics
from robots.urdf import to_urdf, write_urdf
from robots.user_robot import load_user_robot, resolve_robot

CONFIG = """
name = "my_arm"
urdf = "arm.urdf"
ee_link = "ee"
policy_joints = ["joint1", "joint2", "joint3"]
"""


@pytest.fixture()
def user_dir(tmp_path: Path) -> Path:
    write_urdf(get_robot("rv6sl"), tmp_path / "arm.urdf")
    (tmp_path / "arm.toml").write_text(CONFIG)
    return tmp_path


def test_user_urdf_round_trip_matches_the_catalogue_arm(user_dir: Path) -> None:
    ref = get_robot("rv6sl")
    user = load_user_robot(user_dir / "arm.toml")
    assert user.name == "my_arm" and user.dh is None
    assert user.joint_names == ref.joint_names
    np.testing.assert_allclose(user.lower, ref.lower)
    np.testing.assert_allclose(user.upper, ref.upper)
    np.testing.assert_allclose(user.max_velocity, ref.max_velocity)
    np.testing.assert_allclose(user.max_acceleration, ref.max_acceleration)  # same documented defaults
    assert user.policy_joints == (0, 1, 2)
    kin = Kinematics(user)
    for q in np.random.default_rng(0).uniform(ref.lower, ref.upper, size=(25, 6)):
        assert np.linalg.norm(kin.fk_position(q) - dh_ee_position(ref, q)) < 1e-9
    res = kin.ik(dh_ee_position(ref, ref.home + 0.2), joints=user.policy_joints)
    assert res.success


def test_json_config_and_overrides_in_degrees(user_dir: Path) -> None:
    cfg = {"urdf": "arm.urdf", "ee_link": "link6", "policy_joints": ["joint2", "joint3"],
           "joints": {"joint2": {"lower_deg": -45, "upper_deg": 90, "home_deg": 10,
                                 "max_velocity_deg_s": 100}}}
    (user_dir / "other.json").write_text(json.dumps(cfg))
    user = resolve_robot(str(user_dir / "other.json"))
    assert user.name == "other" and user.ee_frame == "link6"
    assert user.policy_joints == (1, 2)
    np.testing.assert_allclose(np.rad2deg([user.lower[1], user.upper[1], user.home[1]]), [-45, 90, 10])
    np.testing.assert_allclose(np.rad2deg(user.max_velocity[1]), 100)
    np.testing.assert_allclose(user.lower[0], get_robot("rv6sl").lower[0])  # others from the URDF


def test_chain_stops_at_the_end_effector_link(user_dir: Path) -> None:
    (user_dir / "short.toml").write_text(CONFIG.replace('"ee"', '"link3"'))
    assert load_user_robot(user_dir / "short.toml").joint_names == ("joint1", "joint2", "joint3")


def test_resolve_robot_takes_names_and_lists_the_known_ones() -> None:
    assert resolve_robot("puma560") == get_robot("puma560")
    with pytest.raises(UnknownRobotError, match="known robots: puma560, rv6sl"):
        resolve_robot("puma561")


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ('urdf = "arm.urdf"\nee_link = "ee"\n', "missing required key 'policy_joints'"),
        (CONFIG + 'colour = "red"\n', r"unknown keys \['colour'\]"),
        (CONFIG.replace('"ee"', '"hand"'), "no link 'hand'"),
        (CONFIG.replace('"joint3"]', '"elbow"]'), "policy_joints"),
        (CONFIG.replace("arm.urdf", "missing.urdf"), "missing.urdf not found"),
        (CONFIG + "[joints.joint9]\nlower_deg = 0\n", "joint9.*not an arm joint"),
        (CONFIG + "[joints.joint2]\nlower = 0\n", r"unknown keys \['lower'\]"),
        (CONFIG + "[joints.joint2]\nhome_deg = 170\n", "home pose lies outside"),
        ("urdf = [\n", "not valid TOML"),
    ],
)
def test_malformed_configs_name_what_is_wrong(user_dir: Path, config: str, match: str) -> None:
    (user_dir / "bad.toml").write_text(config)
    with pytest.raises(RobotConfigError, match=match):
        load_user_robot(user_dir / "bad.toml")


def _with_urdf(user_dir: Path, text: str) -> Path:
    (user_dir / "arm.urdf").write_text(text)
    return user_dir / "arm.toml"


def test_malformed_urdfs_name_what_is_wrong(user_dir: Path) -> None:
    good = to_urdf(get_robot("rv6sl"))
    cases = {
        good[: len(good) // 2]: "not well-formed XML",
        good.replace('type="revolute"', 'type="continuous"', 1): "joint1' is continuous",
        good.replace('velocity="', 'velocity="-', 1): "no usable max velocity.*max_velocity_deg_s",
        good.replace('lower="', 'lower="abc', 1): "lower='abc.*' is not a number",
        good.replace("<robot ", "<robut ").replace("</robot>", "</robut>"): "expected <robot>",
    }
    for text, match in cases.items():
        with pytest.raises(RobotConfigError, match=match):
            load_user_robot(_with_urdf(user_dir, text))


def test_missing_config_file_and_wrong_suffix(tmp_path: Path) -> None:
    with pytest.raises(RobotConfigError, match="not found"):
        resolve_robot(str(tmp_path / "nope.toml"))
    (tmp_path / "arm.yaml").write_text("x: 1")
    with pytest.raises(RobotConfigError, match=".toml or .json"):
        load_user_robot(tmp_path / "arm.yaml")


def test_flange_poses_of_a_urdf_arm_match_the_dh_arm_it_was_written_from(user_dir: Path) -> None:
    from robots.dh import dh_fk_batch
    from robots.workspace import flange_poses

    ref = get_robot("rv6sl")
    user = load_user_robot(user_dir / "arm.toml")
    q = np.random.default_rng(1).uniform(ref.lower, ref.upper, size=(10, 6))
    np.testing.assert_allclose(flange_poses(user, q)[:, :3, 3], dh_fk_batch(ref, q)[:, -1, :3, 3], atol=1e-9)
    np.testing.assert_allclose(flange_poses(ref, q), dh_fk_batch(ref, q)[:, -1])
