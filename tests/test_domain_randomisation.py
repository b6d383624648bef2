"""Domain randomisation of training episodes (reach_stack.randomisation): draws, the scene they set, the
nominal env left alone, the record in run folders and checkpoints, bad ranges refused."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from hal.sim import scene as scene_module
from hal.sim.lighting import LightConfig, varied_light
from hal.sim.scene import CameraConfig, SimScene, turned_camera
from policies.checkpoint import CheckpointMetadata, load_checkpoint, save_checkpoint
from reach_stack.env import ReachConfig, ReachEnv
from reach_stack.errors import ReachError
from reach_stack.policy_files import policy_env_config
from reach_stack.randomisation import (
    Randomisation,
    SceneRandomiser,
    episode_rng,
    get_randomisation,
    randomisation_record,
    trained_randomisation,
)
from reach_stack.scene_objects import TargetBodies
from reach_stack.train import TrainConfig, reach_config, stored_train_config
from robots.catalogue import get_robot
from robots.description import scaled
from robots.workspace import ee_positions

ROBUST = get_randomisation("robust-v1")
SEEDS = (3, 11, 2**56 + 7)  # an explicit seed and one of a TRAIN stream's (reach_stack.seeds)


def _env(randomisation: Randomisation | None = None, **overrides) -> ReachEnv:
    extra = {} if randomisation is None else {"randomisation": randomisation}
    return ReachEnv(robot="puma560", action_set="fine+stop", **{**extra, **overrides})


def _tool(env: ReachEnv, q_rad: np.ndarray) -> np.ndarray:
    env.arm.teleport(q_rad)
    return env.world.true_ee_position()


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


# ---------------------------------------------------------------- draws
def test_draws_lie_within_their_ranges():
    for seed in range(50):
        draw = ROBUST.draw(episode_rng(seed), n_links=6, n_observed_joints=3)
        assert len(draw.link_scale) == 6 and all(0.90 <= f <= 1.25 for f in draw.link_scale)
        assert all(abs(s) <= ROBUST.camera_shift_m for s in draw.camera_shift_m)
        assert all(abs(t) <= math.radians(ROBUST.camera_turn_deg) for t in draw.camera_turn_rad)
        assert all(abs(t) <= math.radians(ROBUST.light_turn_deg) for t in draw.light_turn_rad)
        assert all(0.75 <= f <= 1.25 for f in draw.light_scale)
        shifts = (draw.target_colour_shift, draw.marker_colour_shift, draw.floor_colour_shift, draw.arm_colour_shift)
        assert all(abs(c) <= ROBUST.colour_shift for shift in shifts for c in shift)
        assert 0.8 <= draw.target_scale <= 1.2
        assert len(draw.joint_offset_rad) == 3 and all(abs(o) <= ROBUST.joint_offset_rad for o in draw.joint_offset_rad)


def test_the_same_seed_draws_the_same_values_and_another_seed_others():
    first = [ROBUST.draw(episode_rng(seed), 6, 3) for seed in SEEDS]
    again = [ROBUST.draw(episode_rng(seed), 6, 3) for seed in SEEDS]
    assert first == again
    assert len({draw.link_scale for draw in first}) == len(SEEDS)
    assert len({draw.camera_shift_m for draw in first}) == len(SEEDS)


def test_widening_one_range_leaves_the_other_values_as_they_were():
    narrow = Randomisation(camera_shift_m=0.03, target_scale=(0.8, 1.2))
    wide = dataclasses.replace(narrow, link_scale=(0.9, 1.25))
    a, b = narrow.draw(episode_rng(5), 6, 3), wide.draw(episode_rng(5), 6, 3)
    assert a.camera_shift_m == b.camera_shift_m and a.target_scale == b.target_scale
    assert a.link_scale != b.link_scale


# ---------------------------------------------------------------- the env
def test_randomisation_none_leaves_frames_and_joints_bit_identical_to_the_unrandomised_env():
    plain, none = _env(joint_input=True), _env(get_randomisation("none"), joint_input=True)
    try:
        for seed in SEEDS:
            (obs_a, info_a), (obs_b, info_b) = plain.reset(seed=seed), none.reset(seed=seed)
            for action in (1, 4, 1):
                np.testing.assert_array_equal(obs_a["pixels"], obs_b["pixels"])
                np.testing.assert_array_equal(obs_a["joints"], obs_b["joints"])
                np.testing.assert_array_equal(info_a["target_m"], info_b["target_m"])
                obs_a, *_, info_a = plain.step(action)
                obs_b, *_, info_b = none.step(action)
            assert none.episode_draw is None
    finally:
        plain.close()
        none.close()


def test_randomised_episodes_differ_between_seeds_and_repeat_for_the_same_seed():
    a, b = _env(ROBUST), _env(ROBUST)
    try:
        frames_a = [a.reset(seed=seed)[0] for seed in SEEDS]
        frames_b = [b.reset(seed=seed)[0] for seed in SEEDS]
        for x, y in zip(frames_a, frames_b, strict=True):
            np.testing.assert_array_equal(x, y)
        assert not np.array_equal(frames_a[0], frames_a[1])
    finally:
        a.close()
        b.close()


def test_randomisation_does_not_shift_the_target_draws():
    """The targets come from the env's own stream: a randomised env without link lengths places them where
    the nominal env does; with link lengths they are the same joint offsets on the episode's arm."""
    plain, looks_only = _env(), _env(dataclasses.replace(ROBUST, link_scale=(1.0, 1.0)))
    links = _env(ROBUST)
    try:
        for seed in SEEDS:
            nominal_target = plain.reset(seed=seed)[1]["target_m"]
            np.testing.assert_array_equal(looks_only.reset(seed=seed)[1]["target_m"], nominal_target)
            target = links.reset(seed=seed)[1]["target_m"]
            desc = plain.description
            offsets = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed))).uniform(
                -np.asarray(plain.config.target.span_deg), plain.config.target.span_deg)
            q = desc.home.copy()
            q[list(desc.policy_joints)] += np.radians(offsets)
            np.testing.assert_allclose(ee_positions(plain.description, q[None])[0], nominal_target, atol=1e-9)
            episode_arm = scaled(desc, links.episode_draw.link_scale)
            np.testing.assert_allclose(target, ee_positions(episode_arm, q[None])[0], atol=1e-9)
    finally:
        for env in (plain, looks_only, links):
            env.close()


def test_the_link_scale_changes_the_simulated_arms_forward_kinematics():
    plain, env = _env(), _env(Randomisation(link_scale=(0.9, 1.25)))
    try:
        desc = plain.description
        q = desc.home + np.radians([15.0, -10.0, 20.0, 10.0, -15.0, 5.0])
        nominal_tool = _tool(plain, q)
        for seed in SEEDS:
            env.reset(seed=seed)
            factors = env.episode_draw.link_scale
            assert not np.allclose(factors, 1.0)
            expected = ee_positions(scaled(desc, factors), q[None])[0]
            tool = _tool(env, q)
            np.testing.assert_allclose(tool, expected, atol=1e-6)
            gap = np.linalg.norm(expected - ee_positions(desc, q[None])[0])
            assert gap > 0.01
            np.testing.assert_allclose(np.linalg.norm(tool - nominal_tool), gap, atol=1e-6)
    finally:
        plain.close()
        env.close()


def test_the_camera_stays_framed_on_the_runs_arm_when_only_the_links_vary():
    plain, env = _env(), _env(Randomisation(link_scale=(0.9, 1.25)))
    try:
        env.reset(seed=3)
        camera, nominal = env.world.scene.camera, plain.world.scene.camera
        np.testing.assert_allclose(camera.eye_m, nominal.eye_m, atol=1e-12)
        np.testing.assert_allclose(camera.look_at_m, nominal.look_at_m, atol=1e-12)
    finally:
        plain.close()
        env.close()


def test_the_camera_moves_and_turns_within_its_range():
    plain, env = _env(), _env(Randomisation(camera_shift_m=0.03, camera_turn_deg=3.0))
    try:
        base = plain.world.scene.camera
        for seed in SEEDS:
            env.reset(seed=seed)
            cam = env.world.scene.camera
            shift = np.subtract(cam.eye_m, base.eye_m)
            assert np.all(np.abs(shift) <= 0.03 + 1e-12) and np.linalg.norm(shift) > 0
            view = np.subtract(cam.look_at_m, cam.eye_m)
            turned = _angle_deg(view, np.subtract(base.look_at_m, base.eye_m))
            assert 0 < turned <= 2 * 3.0 + 1e-9  # yaw and pitch, each up to 3 deg
    finally:
        plain.close()
        env.close()


def test_observed_joints_carry_the_episode_offset_and_noise_only_when_randomised():
    env = _env(Randomisation(joint_offset_rad=0.01, joint_noise_rad=0.001), joint_input=True)
    try:
        joints = list(env.description.policy_joints)
        span = env.description.upper[joints] - env.description.lower[joints]
        obs, _ = env.reset(seed=3)
        offset = np.asarray(env.episode_draw.joint_offset_rad)
        error_rad = (obs["joints"] - env.normalised_joints()) * span / 2
        assert np.all(np.abs(error_rad - offset) < 5 * 0.001 + 1e-5)  # float32 normalisation: ~1e-6 rad
        assert not np.allclose(error_rad, 0.0)
        second = env.observed_joints()
        assert not np.array_equal(second, obs["joints"])  # fresh noise each reading
    finally:
        env.close()


def test_randomisation_needs_a_dh_arm_to_vary_link_lengths():
    scene = SimScene(get_robot("puma560"))
    try:
        urdf_arm = dataclasses.replace(get_robot("puma560"), dh=None, urdf_path="arm.urdf")
        with pytest.raises(ReachError, match="needs a DH robot"):
            SceneRandomiser(scene, TargetBodies(scene), urdf_arm, ROBUST)
    finally:
        scene.close()


# ---------------------------------------------------------------- scene pieces
def test_turned_camera_keeps_a_zero_turn_and_yaws_about_the_vertical():
    camera = CameraConfig(eye_m=(2.0, 0.0, 1.0), look_at_m=(0.0, 0.0, 1.0))
    same = turned_camera(camera, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    np.testing.assert_allclose([*same.eye_m, *same.look_at_m, *same.up], [*camera.eye_m, *camera.look_at_m, *camera.up])
    yawed = turned_camera(camera, (0.0, 0.1, 0.0), (math.pi / 2, 0.0, 0.0))
    np.testing.assert_allclose(yawed.eye_m, (2.0, 0.1, 1.0))
    np.testing.assert_allclose(yawed.look_at_m, (2.0, -1.9, 1.0), atol=1e-12)  # -x turned +90 deg: -y
    rolled = turned_camera(camera, (0.0, 0.0, 0.0), (0.0, 0.0, math.radians(10)))
    assert _angle_deg(np.asarray(rolled.up), np.asarray(camera.up)) == pytest.approx(10.0)


def test_varied_light_turns_the_direction_and_scales_the_coefficients():
    light = LightConfig()
    same = varied_light(light, 0.0, 0.0, 1.0, 1.0)
    np.testing.assert_allclose(same.direction, light.direction)
    varied = varied_light(light, math.radians(20), 0.0, 0.8, 1.2)
    horizontal = lambda d: np.array([d[0], d[1], 0.0])  # noqa: E731
    assert _angle_deg(horizontal(varied.direction), horizontal(light.direction)) == pytest.approx(20.0)
    assert varied.ambient == pytest.approx(0.8 * light.ambient) and varied.diffuse == pytest.approx(1.2 * light.diffuse)


def test_restyle_resizes_the_target_and_keeps_it_in_place():
    scene = SimScene(get_robot("puma560"))
    try:
        bodies = TargetBodies(scene)
        bodies.place(np.array([[0.5, -0.2, 0.4]]))
        bodies.restyle(dataclasses.replace(bodies.looks, radius_m=0.1, rgba=(0.2, 0.4, 0.9, 1.0)))
        (ball,) = bodies._targets
        (shape,) = scene_module.p.getVisualShapeData(ball, physicsClientId=scene._client)
        assert shape[3][0] == pytest.approx(0.1) and shape[7] == pytest.approx((0.2, 0.4, 0.9, 1.0))
        position, _ = scene_module.p.getBasePositionAndOrientation(ball, physicsClientId=scene._client)
        np.testing.assert_allclose(position, (0.5, -0.2, 0.4))
        with pytest.raises(ReachError, match="colours and the target radius only"):
            bodies.restyle(dataclasses.replace(bodies.looks, marker_radius_m=0.02))
    finally:
        scene.close()


# ---------------------------------------------------------------- records
def test_the_robust_preset_trains_under_robust_v1_and_none_elsewhere():
    assert TrainConfig(preset="robust").preset == "robust-v1"
    assert TrainConfig(preset="robust").randomise == "robust-v1"
    assert TrainConfig(preset="fast").randomise == "none"
    assert TrainConfig(preset="robust", randomise="none").randomise == "none"
    assert reach_config(TrainConfig(preset="robust")).randomisation == ROBUST


def test_the_randomisation_round_trips_through_config_json_and_a_checkpoint(tmp_path):
    config = TrainConfig(preset="robust")
    sections = {"train": dataclasses.asdict(config), "env": dataclasses.asdict(reach_config(config))}
    stored = json.loads(json.dumps(sections))
    assert stored_train_config(stored["train"], {}).randomise == "robust-v1"
    env = dict(stored["env"])
    assert ReachConfig(**env).randomisation == ROBUST
    old = {k: v for k, v in dataclasses.asdict(TrainConfig()).items() if k != "randomise"}  # stored before it
    assert stored_train_config(old, {}).randomise == "none"

    meta = CheckpointMetadata(robot="puma560", action_set="fine+stop", n_actions=7, network="drl1",
                              extra={"randomisation": randomisation_record("robust-v1", ROBUST)})
    save_checkpoint(tmp_path / "p.pt", {}, meta)
    loaded = load_checkpoint(tmp_path / "p.pt").metadata
    assert trained_randomisation(loaded.extra) == ROBUST
    assert trained_randomisation({}) == Randomisation()  # a file without it trained un-randomised
    assert policy_env_config(loaded, "random").randomisation.is_none  # eval and deploy never randomise


@pytest.mark.parametrize(("changes", "message"), [
    ({"link_scale": (1.2, 1.0)}, r"link_scale = \(1.2, 1\) is invalid: .* lo <= hi"),
    ({"link_scale": (0.1, 1.0)}, r"link_scale .* 0.5 <= lo"),
    ({"link_scale": (1.0, float("nan"))}, r"link_scale .* invalid"),
    ({"target_scale": 1.2}, r"target_scale = 1.2 is invalid: give two numbers"),
    ({"camera_shift_m": -0.01}, r"camera_shift_m = -0.01 is invalid: it must be a number in \[0, 0.25\]"),
    ({"camera_turn_deg": 45.0}, r"camera_turn_deg .* \[0, 15\]"),
    ({"joint_noise_rad": "0.1"}, r"joint_noise_rad = '0.1' is invalid"),
])
def test_bad_ranges_are_refused_naming_the_field_and_what_is_valid(changes, message):
    with pytest.raises(ReachError, match=message):
        Randomisation(**changes)


def test_unknown_names_and_fields_are_refused_with_the_valid_ones():
    with pytest.raises(ReachError, match="unknown randomisation 'robust'; valid: none, robust-v1"):
        TrainConfig(randomise="robust")
    with pytest.raises(ReachError, match=r"unknown fields \['camera_jitter'\]"):
        Randomisation.from_dict({"camera_jitter": 0.1})


def test_a_short_training_run_with_the_robust_preset_records_its_randomisation(tmp_path, capsys):
    from reach_stack.cli import main

    out = tmp_path / "run"
    code = main(["train", "--preset", "robust", "--steps", "100", "--heldout-episodes", "0", "--eval-every", "100",
                 "--eval-episodes", "1", "--checkpoint-every", "100", "--joint-input", "--threads", "1",
                 "--set", "learning_starts=50", "--set", "batch_size=8", "--no-progress", "--out", str(out)])
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["randomise"] == "robust-v1" and config["train"]["preset"] == "robust-v1"
    assert Randomisation.from_dict(config["env"]["randomisation"]) == ROBUST
    meta = load_checkpoint(out / "checkpoints" / "latest.pt").metadata
    assert meta.extra["randomisation"]["name"] == "robust-v1"
    assert trained_randomisation(meta.extra) == ROBUST


def test_render_draws_a_grid_of_randomised_episodes(tmp_path, capsys):
    import cv2

    from reach_stack.cli import main

    assert main(["render", "--randomise", "robust-v1", "--episodes", "3", "-o", str(tmp_path / "grid.png")]) == 0
    grid = cv2.imread(str(tmp_path / "grid.png"))
    assert grid.shape == (2 * 160, 2 * 2 * 160, 3)  # two rows of two episodes, each input and colour view
    left, right = grid[:160, 160:320], grid[:160, 480:640]
    assert not np.array_equal(left, right)
    assert "3 episodes randomised by robust-v1" in capsys.readouterr().out
