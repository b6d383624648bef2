"""The pybullet backend: kinematic and dynamic motion, privileged info, rendering, randomisation hooks."""

from __future__ import annotations

import numpy as np
import pytest

import hal.sim.scene as scene_module
from hal.arm import ArmConfig
from hal.sim.arm import SimArm
from hal.sim.scene import LightConfig, SimScene
from robots.catalogue import get_robot
from robots.description import scaled
from robots.dh import dh_ee_position
from robots.workspace import ee_positions, sample_joint_configurations

ROBOTS = ("puma560", "rv6sl")


@pytest.fixture
def scene():
    s = SimScene(get_robot("puma560"))
    yield s
    s.close()


def home_ee(scene: SimScene) -> np.ndarray:
    return ee_positions(scene.description, scene.description.home[None])[0]


def changed_pixels(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.count_nonzero(np.any(a != b, axis=2)))


def recorded_writes(arm: SimArm, monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray]:
    written: list[np.ndarray] = []
    original = arm._driver_write

    def recording(positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        written.append(np.array(positions_rad))
        original(positions_rad, velocities_rad_s)

    monkeypatch.setattr(arm, "_driver_write", recording)
    return written


# ---------------------------------------------------------------------- motion
def test_direct_motion_reaches_the_goal_at_once():
    with SimArm(get_robot("puma560"), ArmConfig(motion="direct")) as arm:
        start = arm.read_state().positions_rad
        delta = np.radians([5.0, -5.0, 5.0, 2.0, -2.0, 2.0])
        applied = arm.send_joint_delta(delta)
        np.testing.assert_allclose(applied, delta, atol=1e-12)
        np.testing.assert_allclose(arm.read_state().positions_rad, start + delta, atol=1e-12)
        assert not arm.is_moving


@pytest.mark.parametrize("robot", ROBOTS)
def test_smooth_motion_follows_the_setpoints_and_settles_at_the_goal(robot, monkeypatch):
    with SimArm(get_robot(robot), ArmConfig(motion="smooth")) as arm:
        written = recorded_writes(arm, monkeypatch)
        start = arm.read_state().positions_rad
        delta = np.radians([8.0, -8.0, 8.0, 5.0, -5.0, 5.0])
        goal = start + arm.send_joint_delta(delta)
        arm._advance()
        first = arm.read_state().positions_rad
        assert np.max(np.abs(first - start)) < 0.05 * np.max(np.abs(delta))  # no teleport
        tracking = []
        while arm.is_moving:
            arm._advance()
            tracking.append(np.max(np.abs(arm.read_state().positions_rad - written[-1])))
        assert len(written) > 20  # a streamed trajectory, not one jump
        steps = np.abs(np.diff(np.array(written), axis=0))
        assert np.all(steps <= arm.description.max_velocity * arm.config.dt_s * (1 + 1e-6) + 1e-12)
        np.testing.assert_allclose(written[-1], goal, atol=1e-9)
        assert max(tracking) < 0.01  # the position servo keeps up with ruckig (moves of 0.14 rad)
        state = arm.settle(timeout_s=5.0)
        assert np.max(np.abs(state.positions_rad - goal)) < 1e-3
        for _ in range(50):  # and holds against gravity
            arm._advance()
        assert np.max(np.abs(arm.read_state().positions_rad - goal)) < 1e-3


def test_sim_time_advances_by_one_control_period_per_advance():
    with SimArm(get_robot("rv6sl"), ArmConfig(motion="smooth", control_rate_hz=200.0)) as arm:
        t0 = arm.read_state().timestamp_s
        for _ in range(10):
            arm._advance()
        assert arm.read_state().timestamp_s - t0 == pytest.approx(10 / 200.0)
        assert arm.camera.read().timestamp_s == pytest.approx(t0 + 10 / 200.0)


# ---------------------------------------------------------------------- privileged information
@pytest.mark.parametrize("robot", ROBOTS)
def test_ee_position_is_the_dh_forward_kinematics_of_the_joint_state(robot):
    desc = get_robot(robot)
    with SimArm(desc, ArmConfig(motion="direct")) as arm:
        configs = sample_joint_configurations(desc, 5, np.random.default_rng(7), joints=range(desc.n_joints))
        for q in configs:
            arm.teleport(q)
            measured = arm.read_state().positions_rad
            np.testing.assert_allclose(measured, q, atol=1e-12)
            np.testing.assert_allclose(arm.ee_position(), dh_ee_position(desc, measured), atol=1e-6)


def test_scene_methods_before_connect_raise_a_not_connected_error():
    from hal.errors import NotConnectedError

    arm = SimArm(get_robot("puma560"))
    with pytest.raises(NotConnectedError, match="connect"):
        arm.ee_position()


# ---------------------------------------------------------------------- rendering
def test_render_default_is_84x84_rgb_uint8_and_honours_a_requested_size(scene):
    image = scene.render()
    assert image.shape == (84, 84, 3) and image.dtype == np.uint8
    assert image.std() > 0
    wide = scene.render(160, 120)
    assert wide.shape == (120, 160, 3) and wide.dtype == np.uint8
    assert scene.render().shape == (84, 84, 3)  # a one-off size does not stick


def test_render_uses_tiny_renderer_without_shadow_or_mask(scene, monkeypatch):
    calls = []
    original = scene_module.p.getCameraImage

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return original(*args, **kwargs)

    monkeypatch.setattr(scene_module.p, "getCameraImage", spy)
    scene.render()
    scene.render()
    assert len(calls) == 3  # one image per frame, and the floor backdrop's once for the camera
    for kwargs in calls:
        assert kwargs["renderer"] == scene_module.p.ER_TINY_RENDERER
        assert kwargs["shadow"] == 0
        assert kwargs["flags"] & scene_module.p.ER_NO_SEGMENTATION_MASK


def test_the_arm_is_in_view_and_moving_it_changes_the_picture():
    with SimArm(get_robot("rv6sl"), ArmConfig(motion="direct")) as arm:
        before = arm.camera.read().image
        arm.send_joint_delta(np.radians([10.0, 0, 0, 0, 0, 0]))
        after = arm.camera.read().image
    assert changed_pixels(before, after) > 20


# ---------------------------------------------------------------------- randomisation hooks
def test_moving_a_prop_changes_the_picture(scene):
    ee = home_ee(scene)
    ball = scene.add_visual_sphere(0.08, (1.0, 0.95, 0.2, 1.0))
    scene.set_body_pose(ball, ee + [0.0, -0.25, 0.0])
    left = scene.render()
    scene.set_body_pose(ball, ee + [0.0, -0.25, 0.0])
    assert changed_pixels(left, scene.render()) == 0  # deterministic renders
    scene.set_body_pose(ball, ee + [-0.2, 0.2, 0.0])
    assert changed_pixels(left, scene.render()) > 20


def test_a_following_prop_sits_at_the_tool_point_in_every_frame(scene):
    ball = scene.add_visual_sphere(0.05, (0.1, 0.9, 0.3, 1.0))
    scene.follow_ee(ball)
    q = scene.description.home + np.radians([15.0, -10.0, 10.0, 0.0, 0.0, 0.0])
    scene.set_joint_positions(q)
    scene.render()
    position, _ = scene_module.p.getBasePositionAndOrientation(ball, physicsClientId=scene._client)
    np.testing.assert_array_equal(position, scene.ee_position())


def test_a_disc_prop_is_a_flat_cylinder_of_the_given_size(scene):
    disc = scene.add_visual_disc(0.08, 0.002, (0.12, 0.12, 0.12, 1.0))
    (shape,) = scene_module.p.getVisualShapeData(disc, physicsClientId=scene._client)
    assert shape[2] == scene_module.p.GEOM_CYLINDER
    np.testing.assert_allclose(shape[3][:2], [0.002, 0.08])  # pybullet's cylinder dimensions: length, radius


@pytest.mark.parametrize("factor", [0.8, 1.25])
def test_rebuild_with_a_scaled_arm_moves_the_ee_as_fk_predicts(scene, factor):
    desc = scene.description
    base_ee = scene.ee_position()
    base_image = scene.render()
    big = scaled(desc, factor)
    scene.rebuild(big)
    q = desc.home + np.radians([10.0, -10.0, 10.0, 0.0, 0.0, 0.0])
    scene.set_joint_positions(q)
    np.testing.assert_allclose(scene.ee_position(), dh_ee_position(big, q), atol=1e-6)
    scene.set_joint_positions(desc.home)
    np.testing.assert_allclose(scene.ee_position(), dh_ee_position(big, desc.home), atol=1e-6)
    assert np.linalg.norm(scene.ee_position() - base_ee) > 0.02
    assert changed_pixels(base_image, scene.render()) > 20


def test_camera_jitter_is_seeded_and_changes_the_view():
    scenes = [SimScene(get_robot("puma560")) for _ in range(3)]
    try:
        plain = scenes[0].render()
        eye = scenes[0].camera.eye_m
        for s, seed in zip(scenes, (1, 1, 2), strict=True):
            s.jitter_camera(np.random.default_rng(seed))
        a, b, c = (s.render() for s in scenes)
        assert scenes[0].camera.eye_m != eye
        np.testing.assert_array_equal(a, b)
        assert changed_pixels(a, c) > 0
        assert changed_pixels(plain, a) > 0
    finally:
        for s in scenes:
            s.close()


def test_colour_hooks_recolour_robot_prop_and_floor(scene):
    ball = scene.add_visual_sphere(0.08, (1.0, 0.95, 0.2, 1.0))
    scene.set_body_pose(ball, home_ee(scene) + [0.0, -0.2, 0.0])
    base = scene.render().astype(int)
    scene.set_floor_color((0.9, 0.1, 0.1, 1.0))
    red_floor = scene.render().astype(int)
    assert red_floor[..., 0].mean() > base[..., 0].mean() + 20
    assert red_floor[..., 1].mean() < base[..., 1].mean() - 20
    scene.set_robot_color((0.1, 0.9, 0.1, 1.0))
    green_arm = scene.render().astype(int)
    assert changed_pixels(red_floor, green_arm) > 20
    assert green_arm[..., 1].mean() > red_floor[..., 1].mean()
    scene.set_body_color(ball, (0.1, 0.1, 0.9, 1.0))
    blue_target = scene.render().astype(int)
    recoloured = np.any(blue_target != green_arm, axis=2)
    assert np.count_nonzero(recoloured) > 5
    ball = blue_target[recoloured]
    assert np.all(ball[:, 2] > ball[:, 0]) and np.all(ball[:, 2] > ball[:, 1])


def test_light_hook_darkens_the_picture(scene):
    bright = scene.render().astype(float)
    scene.set_light(LightConfig(ambient=0.15, diffuse=0.15, specular=0.0))
    dark = scene.render().astype(float)
    assert dark.mean() < bright.mean() - 20


