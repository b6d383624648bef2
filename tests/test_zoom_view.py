"""The zoomed view: an image window of the camera's view, rendered or cropped alike, found by the target's colour,
stacked beside each frame, stored in replay and policy files."""

import cv2
import numpy as np
import pytest
import torch

from hal.camera import ImageWindow, SimCamera
from hal.errors import CameraError
from hal.sim.scene import SceneConfig, SimScene, camera_matrices, project_point
from policies.checkpoint import CheckpointMetadata, load_checkpoint, save_checkpoint
from policies.errors import CheckpointError, ObservationError
from policies.networks import get_network
from policies.observation import FrameStack, Observation, ObservationSpec
from policies.replay import ReplayBuffer
from reach_stack.env import ReachEnv
from reach_stack.scene_objects import rig_looks
from reach_stack.target_window import target_window, window_detector
from robots.catalogue import get_robot

ZOOMED = ObservationSpec(zoom=4.0)


@pytest.mark.parametrize("bad", [1.0, 0.5, float("inf"), True, "4"])
def test_a_zoom_that_is_not_a_magnification_above_one_is_refused(bad):
    with pytest.raises(ObservationError, match="magnification"):
        ObservationSpec(zoom=bad)


def test_a_zoomed_spec_has_two_views_per_frame_and_round_trips_through_its_table():
    assert ZOOMED.views == 2 and ZOOMED.shape == (8, 84, 84) and ZOOMED.slot_shape == (2, 84, 84)
    assert ObservationSpec.from_dict(ZOOMED.to_dict()) == ZOOMED
    assert "zoom" not in ObservationSpec().to_dict()  # a one-view table is what files without zoom hold
    assert ObservationSpec.from_dict(ObservationSpec().to_dict()).zoom is None


@pytest.mark.parametrize("half", [0.0, -0.1, 1.5])
def test_an_image_window_outside_the_view_fraction_is_refused(half):
    with pytest.raises(CameraError, match="half size"):
        ImageWindow(0.0, 0.0, half)


def test_a_window_near_the_edge_is_moved_inside_the_view():
    assert ImageWindow(0.9, -0.95, 0.25).clamped() == ImageWindow(0.75, -0.75, 0.25)
    assert ImageWindow(0.1, 0.2, 0.25).clamped() == ImageWindow(0.1, 0.2, 0.25)


def test_a_crop_takes_the_window_of_the_centre_square_with_y_up():
    rows, cols = np.mgrid[0:100, 0:140]
    image = np.stack([rows, cols, np.zeros_like(rows)], axis=2).astype(np.uint8)  # a 4:3-ish frame
    crop = ImageWindow(0.5, 0.5, 0.25).crop(image)  # upper right quarter's middle of the centre 100x100 square
    assert crop.shape == (25, 25, 3)
    assert crop[0, 0, 0] == 12 and crop[0, 0, 1] == 20 + 62  # top row 12, column 62 of the square (offset 20)


@pytest.fixture(scope="module")
def scene():
    scene = SimScene(get_robot("puma560"), SceneConfig())
    yield scene
    scene.close()


@pytest.mark.parametrize("centre", [(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4)])
def test_a_rendered_window_is_the_crop_of_a_larger_render(scene, centre):
    window = ImageWindow(*centre, 0.25)
    rendered = cv2.cvtColor(scene.render(window=window), cv2.COLOR_RGB2GRAY).astype(float)
    large = scene.render(336, 336)
    cropped = cv2.resize(window.crop(large), (84, 84), interpolation=cv2.INTER_AREA)
    cropped = cv2.cvtColor(cropped, cv2.COLOR_RGB2GRAY).astype(float)
    other = cv2.cvtColor(cv2.resize(ImageWindow(centre[0] + 0.3, centre[1] - 0.3, 0.25).crop(large), (84, 84),
                                    interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY).astype(float)
    assert np.abs(rendered - cropped).mean() < 6.0  # edges differ by aliasing only
    assert np.abs(rendered - cropped).mean() < 0.5 * np.abs(rendered - other).mean()  # and not another window


def test_a_sim_camera_without_a_window_renderer_crops_its_frame():
    frame = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
    with SimCamera(lambda: frame) as camera:
        read, window = camera.read_window(ImageWindow(0.0, 0.0, 0.5))
    assert np.array_equal(read.image, frame) and np.array_equal(window, frame[21:63, 21:63])


def test_the_frame_stack_puts_each_steps_window_beside_its_frame_and_black_while_not_found():
    stack = FrameStack(ZOOMED)
    wide, zoomed = np.full((84, 84), 10, np.uint8), np.full((84, 84), 200, np.uint8)
    first = stack.reset(wide)
    assert first.shape == (8, 84, 84) and (first[1::2] == 0).all() and (first[0::2] == 10).all()
    later = stack.push(wide, zoomed)
    assert (later[-1] == 200).all() and (later[-2] == 10).all() and (later[-3] == 0).all()
    with pytest.raises(ObservationError, match="one view"):
        FrameStack(ObservationSpec()).reset(wide, zoomed)


def test_the_replay_buffer_stores_both_views_and_samples_the_stacks_it_was_given():
    buffer = ReplayBuffer(64, spec=ZOOMED, rng=0)
    stack = FrameStack(ZOOMED)
    rng = np.random.default_rng(1)
    obs = stack.reset(rng.integers(0, 256, (84, 84), dtype=np.uint8), rng.integers(0, 256, (84, 84), dtype=np.uint8))
    given = {}
    for step in range(6):
        nxt = stack.push(rng.integers(0, 256, (84, 84), dtype=np.uint8), rng.integers(0, 256, (84, 84), dtype=np.uint8))
        buffer.add(Observation(obs), step % 3, 0.0, Observation(nxt), False, step == 5)
        given[step] = (obs, nxt)
        obs = nxt
    batch = buffer.sample(16)
    assert tuple(batch.obs.shape) == (16, 8, 84, 84)
    for row, nxt in zip(batch.obs.numpy(), batch.next_obs.numpy(), strict=True):
        assert any(np.array_equal(row, o) and np.array_equal(nxt, n) for o, n in given.values())


def test_a_network_for_a_zoomed_spec_reads_both_views():
    net = get_network("drl1", 5, ZOOMED)
    assert net.trunk[0].in_channels == 8
    assert tuple(net(torch.zeros(2, 8, 84, 84, dtype=torch.uint8)).shape) == (2, 5)


def test_a_policy_file_keeps_its_zoom_and_refuses_an_implausible_one(tmp_path):
    weights = get_network("drl1", 5, ZOOMED).state_dict()
    meta = CheckpointMetadata(robot="puma560", action_set="fine+stop", n_actions=5, network="drl1",
                              observation=ZOOMED)
    path = save_checkpoint(tmp_path / "zoomed.pt", weights, meta)
    loaded = load_checkpoint(path)
    assert loaded.metadata.observation.zoom == 4.0
    with pytest.raises(CheckpointError, match="zoom"):
        save_checkpoint(tmp_path / "far.pt", weights, CheckpointMetadata(
            robot="puma560", action_set="fine+stop", n_actions=5, network="drl1",
            observation=ObservationSpec(zoom=50.0)))
    assert not (tmp_path / "far.pt").exists()


def test_the_window_is_found_around_the_target_in_the_cameras_own_frame():
    env = ReachEnv(robot="puma560", rig="stand-v1", terminate_on_success=False, zoom=4.0, action_set="fine+stop")
    try:
        found = 0
        for seed in range(12):
            obs, info = env.reset(seed=5000 + seed)
            window = env.zoom_window
            if window is None:
                assert (Observation.from_gym(obs).pixels[1::2] == 0).all()
                continue
            found += 1
            camera = env.world.scene.camera
            truth = project_point(*camera_matrices(camera, camera.eye_m, camera.look_at_m), info["target_m"])
            assert np.hypot(window.centre_x - truth[0], window.centre_y - truth[1]) < 0.03  # < 1.3 px of 84
            assert Observation.from_gym(obs).pixels[1::2].std() > 5  # the window shows something
        assert found >= 10
    finally:
        env.close()


def test_no_window_in_a_frame_without_the_target_ball():
    grey = np.full((84, 84, 3), 120, np.uint8)
    assert target_window(grey, window_detector(rig_looks("stand-v1")), 4.0) is None


def test_the_mock_can_arm_shows_the_zoomed_view_the_simulator_shows():
    """Same pose, same target: the plant camera's window (rendered by the mock) is the sim arm's."""
    from hal.open_arm import ArmSpec, open_arm

    target = np.array([0.55, -0.15, 0.35])
    views = []
    for spec in (ArmSpec(backend="sim", motion="direct"), ArmSpec(backend="can", mock=True)):
        env = ReachEnv(arm=open_arm(get_robot("puma560"), spec), rig="stand-v1", terminate_on_success=False,
                       zoom=4.0, action_set="fine+stop")
        try:
            obs, _ = env.reset(options={"target_m": target})
            assert env.zoom_window is not None
            views.append(Observation.from_gym(obs).pixels.astype(float))
        finally:
            env.close()
    sim, mock = views
    assert np.abs(sim[1] - mock[1]).mean() < 2.0 and sim[1].std() > 5  # the window, and it shows something


def test_a_window_cropped_from_frames_too_small_for_it_is_said_once(caplog):
    """A camera whose frames give the window fewer pixels than the policy's view (an 84x84 stream cropped 4x)
    gets a warning naming the size it needs; a simulated camera that renders the window does not."""
    import logging

    env = ReachEnv(robot="puma560", rig="stand-v1", terminate_on_success=False, zoom=4.0, action_set="fine+stop")
    try:
        with caplog.at_level(logging.WARNING, logger="reach_stack.env"):
            env.reset(seed=5001)
            assert env.zoom_window is not None and not caplog.records  # rendered: as sharp as in training
            env.arm.camera = SimCamera(env.world.scene.render).open()  # no window renderer: it crops its 84x84 frames
            env.reset(seed=5001)
            env.step(0)
        warned = [r.getMessage() for r in caplog.records]
        assert len(warned) == 1 and "336 px" in warned[0] and "21 px of its 84x84 frame" in warned[0]
    finally:
        env.close()


def test_bench_views_scenes_place_the_target_near_the_tool_and_the_window_shows_it_larger():
    from reach_stack.benchmarks.views import MAX_OFFSET_M, fit_offsets, render_scenes

    wide, zoomed, offsets = render_scenes("puma560", "stand-v1", 4.0, 12, seed=3, progress=False)
    assert wide.shape == zoomed.shape == (12, 84, 84) and offsets.shape == (12, 3)
    assert (np.linalg.norm(offsets, axis=1) <= MAX_OFFSET_M + 1e-9).all()

    def ball(view):  # the stand-v1 ball renders light grey, the sky 255
        return np.count_nonzero((view > 190) & (view < 250))

    assert ball(zoomed) > 4 * ball(wide) > 0
    fit = fit_offsets(wide[:, None], offsets, epochs=1, seed=0)
    assert fit["judged"] == 3 and np.isfinite(fit["offset_error_cm_median"])
