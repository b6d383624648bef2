"""The reaching task's World: sim, mock CAN plant and real arm; the task's bodies; the catalogue frames."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from hal.arm import ArmConfig
from hal.camera import SimCamera
from hal.loopback import LoopbackArm
from hal.open_arm import ArmSpec, OpenedArm, open_arm
from hal.sim import scene as scene_module
from hal.sim.scene import SimScene
from reach_stack.env import ReachEnv
from reach_stack.errors import ReachError
from reach_stack.scene_objects import TargetBodies, TargetLooks
from reach_stack.train import TrainConfig, robot_description
from reach_stack.world import HardwareWorld, PlantWorld, SimWorld, world_for
from robots.catalogue import get_robot
from robots.kinematics import Kinematics
from robots.workspace import ee_positions

PUMA = get_robot("puma560")
OFFSET_M = np.array([0.05, -0.1, 0.05])


def _home_ee(desc=PUMA) -> np.ndarray:
    return ee_positions(desc, desc.home[None])[0]


class CountingCamera(SimCamera):
    """A camera of constant frames that counts its reads."""

    def __init__(self, shape: tuple[int, int] = (84, 84), value: int = 90) -> None:
        super().__init__(self._frame, name="counting")
        self.reads = 0
        self._image = np.full((*shape, 3), value, np.uint8)

    def _frame(self) -> np.ndarray:
        self.reads += 1
        return self._image


def _real_arm(initial_rad: np.ndarray | None = None) -> tuple[LoopbackArm, CountingCamera]:
    camera = CountingCamera()
    arm = LoopbackArm(PUMA, ArmConfig(control_rate_hz=1000.0), camera=camera, initial_rad=initial_rad)
    arm.connect()
    arm.enable()
    return arm, camera


# ---------------------------------------------------------------------- which world
def test_world_for_picks_by_what_the_opened_arm_carries():
    arm, _ = _real_arm()
    plant = SimScene(PUMA)
    try:
        assert isinstance(world_for(OpenedArm(arm)), HardwareWorld)
        assert type(world_for(OpenedArm(arm, plant=plant))) is SimWorld
        assert isinstance(world_for(OpenedArm(arm, plant=plant, plant_pose=lambda: PUMA.home)), PlantWorld)
    finally:
        plant.close()
        arm.close()


# ---------------------------------------------------------------------- training sim
def test_sim_world_places_the_target_and_knows_the_truth():
    opened = open_arm(PUMA, ArmSpec(backend="sim", motion="direct"))
    try:
        world = world_for(opened)
        target = _home_ee() + OFFSET_M
        world.place_target(target)
        np.testing.assert_array_equal(world.target_estimate(), target)
        ee = opened.arm.ee_position()
        np.testing.assert_array_equal(world.true_ee_position(), ee)
        assert world.true_distance_m() == pytest.approx(np.linalg.norm(ee - target), abs=1e-12)
        assert world.ee_position().truth and world.distance().truth
        assert world.distance().metres == world.true_distance_m()
        with pytest.raises(ReachError, match="target"):
            world.place_target(np.zeros(6))
    finally:
        opened.close()


def test_sim_world_reset_teleports():
    opened = open_arm(PUMA, ArmSpec(backend="sim", motion="direct"))
    calls: list[np.ndarray] = []
    teleport = opened.teleport
    assert teleport is not None

    def spy(q: np.ndarray) -> None:
        calls.append(q)
        teleport(q)

    try:
        opened.teleport = spy
        world = world_for(opened)
        opened.arm.enable()
        opened.arm.send_joint_delta(np.radians([10.0, -5.0, 5.0, 0.0, 0.0, 0.0]))
        moved = opened.arm.read_state().positions_rad
        world.reset_pose(PUMA.home)
        assert len(calls) == 1
        assert not np.allclose(moved, PUMA.home)
        np.testing.assert_allclose(opened.arm.read_state().positions_rad, PUMA.home, atol=1e-12)
    finally:
        opened.close()


def test_sim_recording_is_a_separate_render_not_a_camera_read(monkeypatch):
    opened = open_arm(PUMA, ArmSpec(backend="sim", motion="direct"))
    try:
        world = world_for(opened)
        reads: list[int] = []
        camera = opened.arm.camera
        original = camera.read

        def spy(max_age_s: float | None = None):
            reads.append(1)
            return original(max_age_s)

        monkeypatch.setattr(camera, "read", spy)
        frame = world.record(160, 120)
        assert frame is not None and frame.shape == (120, 160, 3) and frame.dtype == np.uint8
        assert reads == []
    finally:
        opened.close()


# ---------------------------------------------------------------------- mock CAN plant
def test_plant_world_is_synced_from_the_motors_and_resets_by_moving():
    opened = open_arm(PUMA, ArmSpec(backend="can", mock=True))
    try:
        world = world_for(opened)
        assert isinstance(world, PlantWorld) and opened.teleport is None
        target = _home_ee() + OFFSET_M
        world.place_target(target)
        arm = opened.arm
        arm.enable()
        q = PUMA.home + np.radians([8.0, -6.0, 6.0, 0.0, 0.0, 0.0])
        arm.send_joint_positions(q)
        arm.settle(timeout_s=30.0)
        ee_moved = world.true_ee_position()
        assert ee_moved is not None
        # the motors run their own loop: consecutive reads differ by their holding jitter (well under 1 mm)
        np.testing.assert_allclose(ee_moved, ee_positions(PUMA, opened.plant_pose()[None])[0], atol=1e-4)
        assert np.linalg.norm(ee_moved - _home_ee()) > 0.05  # the plant moved with the motors
        assert world.true_distance_m() == pytest.approx(np.linalg.norm(ee_moved - target), abs=1e-4)
        assert world.distance().truth
        world.reset_pose(PUMA.home)
        np.testing.assert_allclose(arm.read_state().positions_rad, PUMA.home, atol=2e-3)
        np.testing.assert_allclose(world.true_ee_position(), _home_ee(), atol=5e-3)
    finally:
        opened.close()


# ---------------------------------------------------------------------- real arm
def test_hardware_world_has_no_truth_and_flags_its_model_estimate():
    arm, _ = _real_arm()
    try:
        world = world_for(OpenedArm(arm))
        target = _home_ee() + OFFSET_M
        world.place_target(target)
        np.testing.assert_array_equal(world.target_estimate(), target)
        assert world.true_ee_position() is None and world.true_distance_m() is None
        ee, distance = world.ee_position(), world.distance()
        assert not ee.truth and not distance.truth
        np.testing.assert_allclose(ee.position_m, Kinematics(PUMA).fk_position(PUMA.home), atol=1e-12)
        assert distance.metres == pytest.approx(np.linalg.norm(OFFSET_M), abs=1e-9)
    finally:
        arm.close()


def test_hardware_world_reset_moves_the_arm_home():
    start = PUMA.home + np.radians([3.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    arm, _ = _real_arm(initial_rad=start)
    try:
        writes = arm.writes
        world_for(OpenedArm(arm)).reset_pose(PUMA.home)
        assert arm.writes > writes + 1  # streamed set-points, not one teleport
        np.testing.assert_allclose(arm.read_state().positions_rad, PUMA.home, atol=1e-9)
    finally:
        arm.close()


def test_recording_on_a_real_arm_never_reads_the_policy_camera():
    arm, policy_camera = _real_arm()
    try:
        assert world_for(OpenedArm(arm)).record(240, 240) is None
        recorder = CountingCamera(shape=(48, 64), value=200).open()
        world = HardwareWorld(arm, recorder=recorder)
        frame = world.record(240, 240)
        assert frame is not None and frame.shape == (240, 240, 3) and np.all(frame == 200)
        assert policy_camera.reads == 0 and recorder.reads == 1
    finally:
        arm.close()


def test_env_over_a_real_arm_reports_model_estimates_and_records_without_the_policy_camera():
    arm, policy_camera = _real_arm()
    env = ReachEnv(arm=OpenedArm(arm), render_mode="rgb_array")
    try:
        _, info = env.reset(seed=0, options={"target_m": _home_ee() + OFFSET_M})
        assert info["ground_truth"] is False
        assert info["distance_m"] == pytest.approx(np.linalg.norm(OFFSET_M), abs=1e-9)
        reads = policy_camera.reads
        assert env.render() is None
        assert policy_camera.reads == reads
        _, _, _, _, info = env.step(0)
        assert info["ground_truth"] is False and policy_camera.reads == reads + 1  # the observation only
    finally:
        env.close()


def test_env_in_simulation_reports_ground_truth():
    env = ReachEnv(robot="puma560")
    try:
        _, info = env.reset(seed=3)
        assert info["ground_truth"] is True
        assert info["distance_m"] == env.world.true_distance_m()
    finally:
        env.close()


# ---------------------------------------------------------------------- the task's bodies
def test_distance_to_closest_target_picks_the_nearest_of_several():
    scene = SimScene(PUMA)
    try:
        bodies = TargetBodies(scene, TargetLooks(n_targets=3))
        targets = _home_ee() + np.array([[0.3, 0.0, 0.0], [0.0, -0.07, 0.0], [0.0, 0.0, 0.2]])
        bodies.place(targets)
        np.testing.assert_array_equal(bodies.positions_m, targets)
        assert bodies.distance_to_closest_m(scene.ee_position()) == pytest.approx(0.07, abs=1e-6)
        with pytest.raises(ReachError, match="3 targets"):
            bodies.place(targets[:2])
    finally:
        scene.close()


def test_target_shadow_disc_lies_on_the_floor_below_the_target():
    scene = SimScene(PUMA)
    try:
        bodies = TargetBodies(scene)
        target = _home_ee() + [0.05, -0.1, 0.1]
        bodies.place(target[None])
        (shadow,) = bodies.shadows
        position, _ = scene_module.p.getBasePositionAndOrientation(shadow, physicsClientId=scene._client)
        np.testing.assert_allclose(position[:2], target[:2], atol=1e-9)
        assert 0.0 <= position[2] < 0.01  # just above the floor top (z = 0), far below the target
        assert target[2] > 0.1
    finally:
        scene.close()


def test_the_shadow_disc_is_visible_and_can_be_switched_off():
    scenes = SimScene(PUMA), SimScene(PUMA)
    try:
        with_shadow, without = TargetBodies(scenes[0]), TargetBodies(scenes[1], TargetLooks(shadow_rgba=None))
        q = PUMA.home.copy()
        q[list(PUMA.policy_joints)] += np.radians([20.0, -15.0, 15.0])
        target = ee_positions(PUMA, q[None])[0]  # in the policy's target region
        for bodies in (with_shadow, without):
            bodies.place(target[None])
        assert without.shadows == []
        a, b = scenes[0].render().astype(int), scenes[1].render().astype(int)
        darker = a.sum(axis=2) < b.sum(axis=2) - 60
        assert np.count_nonzero(darker) >= 10  # the dark disc shows on the floor of the 84x84 view
        assert np.count_nonzero(np.any(a != b, axis=2)) == np.count_nonzero(darker)  # and nothing else
    finally:
        for s in scenes:
            s.close()


# ---------------------------------------------------------------------- the catalogue frames
# sha256 of frames of the classic-v1 rig (the test policies', tests/policies), taken with the target, shadow and
# marker drawn by the sim scene itself; the task layer's bodies must give the same bytes. A scaled arm's are those
# of its training scene (train --link-scale: the camera framed from the scaled arm's reach).
PINNED = {
    ("puma560", 1.0, "home_obs"): "694ec81e5489fdec775e5d3a0e1c88667bc52c25c4b87e6db1ec2733d4ceafd4",
    ("puma560", 1.0, "moved_320"): "c7fce50297d8bc6c502f232f3f1c92a862a78759adaaf5ec273291ba96b20f08",
    ("puma560", 1.1, "moved_obs"): "9a8ed7ee364e73d1ec9ee419fbf7953d085cc7c18c80b611a80c5c3f3a1a3495",
    ("rv6sl", 1.0, "moved_obs"): "fb8a50c9a7645fa5dbb9de2ca548407e4d827e33aa9d747dfb37d88c2fb74228",
    ("rv6sl", 1.1, "home_320"): "13733a360fd613ac293c4d7a9d77ca1c31d0f1b0484eec78777a6370274347dc",
}
MOCK_PLANT_320 = "9e3ed257e2c9f35af7952d98f06dbfe23533259c239307f5e31e0cda98bd836f"


def _sha(image: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest()


def _training_arm(robot: str, scale: float):
    """The arm of a training run with `--link-scale scale` (its scene frames the camera from its reach)."""
    return robot_description(TrainConfig(robot=robot, link_scale=scale))


@pytest.mark.parametrize(("robot", "scale"), sorted({(r, s) for r, s, _ in PINNED}))
def test_catalogue_frames_are_those_the_policies_were_trained_on(robot, scale):
    env = ReachEnv(arm=open_arm(_training_arm(robot, scale), ArmSpec(backend="sim", motion="direct")))
    try:
        env.reset(seed=5)
        obs, _ = env.reset(seed=1, options={"target_m": info_home(env) + OFFSET_M})
        frames = {"home_obs": obs, "home_320": env.world.record(320, 320)}
        for action in (0, 2, 4, 1):
            obs, *_ = env.step(action)
        frames |= {"moved_obs": obs, "moved_320": env.world.record(320, 320)}
    finally:
        env.close()
    for (r, s, name), digest in PINNED.items():
        if (r, s) == (robot, scale):
            assert _sha(frames[name]) == digest, f"{robot} x{scale} {name} changed"


def info_home(env: ReachEnv) -> np.ndarray:
    """The end effector at home [m] (the env has just reset there)."""
    position = env.world.true_ee_position()
    assert position is not None
    return position


@pytest.mark.parametrize("spec", [ArmSpec(backend="sim", link_scale=1.2), ArmSpec(backend="can", mock=True,
                                                                                 link_scale=1.2)],
                         ids=["sim", "mock-can"])
def test_a_link_scaled_deploy_plant_keeps_the_nominal_arms_camera(spec):
    """A real camera stays where it is when the arm differs from its model: the plant's links are scaled, its
    camera is the nominal arm's (a training scene of the same arm frames it from the longer reach)."""
    nominal = SimScene(PUMA)
    opened = open_arm(PUMA, spec)
    trained = SimScene(_training_arm("puma560", spec.link_scale))
    try:
        assert opened.plant is not None and opened.plant.description.link_scale == (1.2,) * PUMA.n_joints
        assert opened.plant.camera == nominal.camera
        assert trained.camera.eye_m != nominal.camera.eye_m
    finally:
        opened.close()
        nominal.close()
        trained.close()


def test_mock_plant_recording_is_the_trained_frame():
    opened = open_arm(PUMA, ArmSpec(backend="can", mock=True))
    try:
        world = world_for(opened)
        world.place_target(np.array([0.5, -0.2, 0.4]))
        frame = world.record(320, 320)
        assert frame is not None and _sha(frame) == MOCK_PLANT_320
    finally:
        opened.close()


def test_an_episode_on_a_real_arm_says_its_distances_are_model_estimates() -> None:
    """The episode loop carries the world's truth flag: a real arm's distances are never reported as truth."""
    from policies.policy import FunctionPolicy
    from reach_stack.env import ReachEnv
    from reach_stack.rollout import rollout
    from reach_stack.world import HardwareWorld

    arm, _ = _real_arm()
    env = ReachEnv(arm=arm, world=HardwareWorld(arm), max_steps=3)
    try:
        episode = rollout(env, FunctionPolicy(lambda obs: 0), seed=1, target_m=np.array([0.5, 0.1, 0.4]))
    finally:
        env.close()
    assert episode.steps == 3 and not episode.ground_truth and np.isfinite(episode.final_distance_m)
