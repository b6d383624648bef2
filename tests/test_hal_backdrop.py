"""The floor backdrop renders the same frames as drawing the floor in every frame."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import pytest

from hal.sim.scene import LightConfig, SceneConfig, SimScene
from reach_stack.scene_objects import TargetBodies
from robots.catalogue import get_robot
from robots.workspace import ee_positions, sample_joint_configurations


@contextlib.contextmanager
def scene_pair(robot: str) -> Iterator[tuple[tuple[SimScene, SimScene], tuple[TargetBodies, TargetBodies]]]:
    """The same scene twice, the arm at home, with the reaching task's bodies (target, shadow, tool marker):
    floor as a backdrop, floor drawn in every frame."""
    description = get_robot(robot)
    scenes = (SimScene(description, SceneConfig(floor_backdrop=True)),
              SimScene(description, SceneConfig(floor_backdrop=False)))
    try:
        both(scenes, "set_joint_positions", description.home)
        yield scenes, tuple(TargetBodies(s) for s in scenes)
    finally:
        both(scenes, "close")


def both(scenes: tuple[SimScene, SimScene] | tuple[TargetBodies, TargetBodies], method: str, *args) -> None:
    for s in scenes:
        getattr(s, method)(*args)


def assert_same_frames(scenes: tuple[SimScene, SimScene], **size) -> None:
    fast, reference = (s.render(**size) for s in scenes)
    assert fast.shape == reference.shape and fast.dtype == reference.dtype
    differing = int(np.count_nonzero(np.any(fast != reference, axis=2)))
    assert differing == 0, f"{differing} pixels differ from the frame that draws the floor"


@pytest.mark.parametrize("robot", ["puma560", "rv6sl"])
def test_frames_match_the_drawn_floor_at_random_poses_and_targets(robot):
    with scene_pair(robot) as (scenes, bodies):
        rng = np.random.default_rng(3)
        poses = sample_joint_configurations(scenes[0].description, 25, rng)
        targets = ee_positions(scenes[0].description, sample_joint_configurations(scenes[0].description, 25, rng))
        for q, target in zip(poses, targets, strict=True):
            both(scenes, "set_joint_positions", q)
            both(bodies, "place", target[None])
            assert_same_frames(scenes)


def test_frames_match_after_camera_light_and_floor_colour_changes():
    with scene_pair("puma560") as (scenes, bodies):
        both(bodies, "place", np.array([[0.4, -0.2, 0.3]]))
        base = scenes[0].render()
        for seed in range(3):  # domain randomisation: a new camera pose per episode
            for s in scenes:
                s.jitter_camera(np.random.default_rng(seed), eye_std_m=0.1, look_std_m=0.1)
            assert_same_frames(scenes)
        both(scenes, "set_light", LightConfig(direction=(-0.5, 0.4, 1.0), ambient=0.3, diffuse=0.8))
        assert_same_frames(scenes)
        both(scenes, "set_floor_color", (0.8, 0.1, 0.1, 1.0))
        assert_same_frames(scenes)
        assert_same_frames(scenes, width_px=160, height_px=120)  # another size than the camera's
        assert np.any(scenes[0].render() != base)  # the changes did change the frame


def test_bodies_below_the_floor_stay_hidden_behind_it():
    with scene_pair("puma560") as (scenes, _):
        ball = [s.add_visual_sphere(0.15, (1.0, 0.0, 0.0, 1.0)) for s in scenes]
        for s, body in zip(scenes, ball, strict=True):
            s.set_body_pose(body, np.array([0.5, 0.0, -0.3]))
        fast = scenes[0].render()
        assert_same_frames(scenes)
        assert not np.any((fast[..., 0] > 200) & (fast[..., 1] < 50))  # no red pixel shows through
