"""The rigs: stand-v1's stand and marker as the scene draws them, what the localiser finds in them, the rig
names, `render --rig`, and the older rigs' frames kept to the byte."""

from __future__ import annotations

import hashlib
from dataclasses import replace

import cv2
import numpy as np
import pytest

from calibration.localisation import colour_mask
from calibration.sim_capture import TINY_RENDERER_SPHERE_SILHOUETTE
from hal.open_arm import ArmSpec, open_arm
from hal.sim.scene import SimScene
from reach_stack.benchmarks.localisation import truth_calibration
from reach_stack.benchmarks.rig import bench_rig, shown_pixels
from reach_stack.camera_target import LOCALISATION_SIZE_PX, target_detector, target_localiser
from reach_stack.cli import main
from reach_stack.env import ReachConfig, ReachEnv
from reach_stack.errors import ReachError, UnknownNameError
from reach_stack.scene_objects import RIGS, STAND_LENGTH_M, TargetBodies, rig_looks
from robots.catalogue import get_robot
from robots.workspace import ee_positions

PUMA = get_robot("puma560")
STAND = rig_looks("stand-v1")


def _target(desc=PUMA, offsets_deg=(20.0, -15.0, 15.0)) -> np.ndarray:
    """A tool position in the policy's target region, away from the arm at home."""
    q = desc.home.copy()
    q[list(desc.policy_joints)] += np.radians(offsets_deg)
    return ee_positions(desc, q[None])[0]


@pytest.fixture
def stand_scene():
    scene = SimScene(PUMA)
    bodies = TargetBodies(scene, STAND)
    bodies.place(_target()[None])
    yield scene, bodies
    scene.close()


def test_the_stand_rig_has_no_shadow_and_a_vertical_post_from_below_the_floor_to_the_ball(stand_scene):
    scene, bodies = stand_scene
    assert bodies.shadows == []
    (stand,) = bodies.stands
    ball, post = scene.prop_geometry(bodies.targets[0]), scene.prop_geometry(stand)
    assert ball.kind == "sphere" and post.kind == "cylinder"
    length, radius = post.size_m
    assert radius == pytest.approx(STAND.stand_radius_m)
    np.testing.assert_allclose(post.orientation_xyzw, (0.0, 0.0, 0.0, 1.0), atol=1e-12)  # axis along z
    np.testing.assert_allclose(post.position_m[:2], ball.position_m[:2], atol=1e-9)
    top, foot = post.position_m[2] + length / 2, post.position_m[2] - length / 2
    assert top == pytest.approx(ball.position_m[2] - ball.size_m[0], abs=1e-9)  # touches the ball's bottom
    assert foot < 0.0  # from under the floor's top face: no gap above the floor


def test_a_restyled_ball_of_another_radius_still_sits_on_its_stand(stand_scene):
    scene, bodies = stand_scene
    bodies.restyle(replace(STAND, radius_m=0.06))
    ball, post = scene.prop_geometry(bodies.targets[0]), scene.prop_geometry(bodies.stands[0])
    assert ball.size_m[0] == pytest.approx(0.06)
    assert post.position_m[2] + post.size_m[0] / 2 == pytest.approx(ball.position_m[2] - 0.06, abs=1e-9)


def test_a_target_higher_than_a_stand_reaches_is_refused(stand_scene):
    _, bodies = stand_scene
    with pytest.raises(ReachError, match="stand"):
        bodies.place(np.array([[0.5, 0.0, STAND_LENGTH_M + 0.5]]))


def test_the_stand_shows_in_the_policy_frame_below_the_ball_only(stand_scene):
    scene, bodies = stand_scene
    looks = bodies.looks
    mask = shown_pixels(scene, bodies.stands[0], looks.stand_rgba, (84, 84))
    ball = shown_pixels(scene, bodies.targets[0], looks.rgba, (84, 84))
    assert mask.sum() >= 10
    rows_with_ball = np.flatnonzero(ball.any(axis=1))
    assert np.flatnonzero(mask.any(axis=1)).min() >= rows_with_ball.min()  # nothing above the ball's top


def test_only_the_ball_passes_the_localisers_colour_threshold(stand_scene):
    scene, bodies = stand_scene
    detector = target_detector(STAND)
    for body in (bodies.stands[0], bodies.marker):  # the colours the scene holds, not the rig's numbers
        rgba = scene.prop_geometry(body).rgba
        swatch = np.full((4, 4, 3), np.round(np.asarray(rgba[:3]) * 255), np.uint8)
        assert not colour_mask(swatch, detector).any(), f"body colour {rgba} is in the target's hue band"
    frame = scene.render(*LOCALISATION_SIZE_PX)
    assert colour_mask(frame, detector).sum() > 200
    scene.set_body_color(bodies.targets[0], (*STAND.rgba[:3], 0.0))  # hide the ball: post, marker, arm remain
    assert not colour_mask(scene.render(*LOCALISATION_SIZE_PX), detector).any()


def test_the_localiser_finds_the_ball_on_its_stand():
    calibration = truth_calibration(PUMA)
    localiser = target_localiser(calibration, STAND, TINY_RENDERER_SPHERE_SILHOUETTE)
    scene = SimScene(PUMA)
    try:
        bodies = TargetBodies(scene, STAND)
        for offsets in ((20.0, -15.0, 15.0), (-25.0, 10.0, -10.0), (35.0, 5.0, 20.0)):
            target = _target(PUMA, offsets)
            bodies.place(target[None])
            located = localiser.locate(scene.render(*LOCALISATION_SIZE_PX))
            assert located is not None, offsets
            assert np.linalg.norm(located.position_m - target) < 0.01, offsets
    finally:
        scene.close()


def test_the_stand_rig_marker_shows_near_the_target_where_classic_hides_it():
    stand = bench_rig(PUMA, "stand-v1", n_poses=3, distances_cm=(2.0, 1.0), seed=7, progress=False)
    classic = bench_rig(PUMA, "classic-v1", n_poses=3, distances_cm=(2.0, 1.0), seed=7, progress=False)
    for row in stand["marker"]:
        assert row["cases"] > 0 and row["visible_640x480"] == 1.0, row
    for row in classic["marker"]:
        assert row["cases"] > 0 and row["visible_84"] == 0.0, row  # inside the classic ball
    assert stand["stand"]["median_px_84"] > 0


def test_unknown_rig_names_are_refused_with_the_list(tmp_path, capsys):
    with pytest.raises(UnknownNameError) as error:
        rig_looks("stand-v9")
    for name in RIGS:
        assert name in str(error.value)
    with pytest.raises(UnknownNameError, match="stand-v1"):
        ReachConfig(rig="stand-v9").validate()
    with pytest.raises(SystemExit):
        main(["render", "--rig", "stand-v9", "-o", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert "stand-v9" in err and all(name in err for name in RIGS)


def test_render_rig_writes_a_png_of_that_rig(tmp_path, capsys):
    pictures = {}
    for rig in ("stand-v1", "classic-v1"):
        out = tmp_path / f"{rig}.png"
        assert main(["render", "--rig", rig, "--seed", "3", "-o", str(out)]) == 0
        pictures[rig] = cv2.imread(str(out))
        assert pictures[rig] is not None and pictures[rig].ndim == 3
    assert pictures["stand-v1"].shape == pictures["classic-v1"].shape
    assert np.any(pictures["stand-v1"] != pictures["classic-v1"])


# sha256 of marker-v1 frames as the rig drew them before stands existed (classic-v1's: tests/test_world.py)
MARKER_V1 = {
    ("puma560", "home_obs"): "b33971f87852d4bd5d4821d8bbc7512789aa8532b728602f4b8922f95515ffbf",
    ("puma560", "moved_320"): "cd42b1adf5818802c2301c2617d525a0360a7e0717f3bda275fbec43fb42981d",
    ("rv6sl", "moved_obs"): "9ccd7e4e9dc0a5cd01822b9892d7aa3b73a8a99a83096f3d2f205ad5ad9574ba",
}


@pytest.mark.parametrize("robot", sorted({r for r, _ in MARKER_V1}))
def test_marker_v1_frames_are_unchanged(robot):
    env = ReachEnv(arm=open_arm(get_robot(robot), ArmSpec(backend="sim", motion="direct")), rig="marker-v1")
    try:
        env.reset(seed=5)
        home = env.world.true_ee_position()
        obs, _ = env.reset(seed=1, options={"target_m": home + np.array([0.05, -0.1, 0.05])})
        frames = {"home_obs": obs, "home_320": env.world.record(320, 320)}
        for action in (0, 2, 4, 1):
            obs, *_ = env.step(action)
        frames |= {"moved_obs": obs, "moved_320": env.world.record(320, 320)}
    finally:
        env.close()
    for (r, name), digest in MARKER_V1.items():
        if r == robot:
            assert hashlib.sha256(np.ascontiguousarray(frames[name]).tobytes()).hexdigest() == digest, name


def test_deploy_draws_the_rig_the_policy_was_trained_in(monkeypatch, tmp_path, capsys):
    """A stand-v1 policy deployed sees the stand-v1 ball on its post, not the default rig's: deploy opens the
    backend with the file's rig, and the opened world draws it (sim and the mock CAN arm's plant alike)."""
    from policies.checkpoint import CheckpointMetadata, save_checkpoint
    from policies.networks import get_network
    from policies.observation import ObservationSpec
    from reach_stack import deploy as deploy_module
    from reach_stack.actions import make_action_set

    asked = []

    def opened_no_arm(model, spec, truth=None, rig=None):
        asked.append(rig)
        raise ReachError("the test stops here, before an arm comes up")

    monkeypatch.setattr(deploy_module, "open_backend", opened_no_arm)
    n_actions = make_action_set("fine+stop", 3).n_actions
    spec = ObservationSpec(joints=3)
    path = save_checkpoint(tmp_path / "stand.pt", get_network("drl1", n_actions, spec).state_dict(),
                           CheckpointMetadata(robot="puma560", action_set="fine+stop", n_actions=n_actions,
                                              network="drl1", observation=spec,
                                              extra={"rig": "stand-v1", "success_threshold_m": 0.02}))
    assert main(["deploy", "--policy", str(path), "--robot", "puma560", "--backend", "sim", "--episodes", "1",
                 "--json", "--out", str(tmp_path / "out")]) == 1
    assert asked == ["stand-v1"] and "the test stops here" in capsys.readouterr().err
    monkeypatch.undo()
    for arm_spec in (ArmSpec(backend="sim", motion="direct"), ArmSpec(backend="can", mock=True)):
        opened, world = deploy_module.open_backend(PUMA, arm_spec, rig="stand-v1")
        try:
            assert world.bodies.looks == rig_looks("stand-v1")
        finally:
            opened.close()
