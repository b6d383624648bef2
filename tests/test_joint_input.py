"""Joint-angle input beside the pixels: the env's dict observation, replay, network, agent, policy files,
and a joint-input policy through train -> eval -> deploy on the mock CAN arm."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from policies.agent import DQNAgent
from policies.checkpoint import load_checkpoint
from policies.errors import ConfigError, ObservationError, PolicyError
from policies.networks import get_network
from policies.observation import FrameStack, split_observation
from policies.presets import get_preset
from policies.replay import ReplayBuffer
from reach_stack.cli import main
from reach_stack.env import ReachEnv
from reach_stack.policy_files import checkpoint_policy

JOINTS = 3


def frame_for(i: int) -> np.ndarray:
    return np.full((84, 84), i % 256, np.uint8)


def joints_for(i: int) -> np.ndarray:
    """The joint vector stored with frame `i` (a function of it, so a sample can be checked)."""
    return np.array([i / 1000, -i / 1000, 0.5], np.float32)


def fill(buffer: ReplayBuffer, episodes: int, length: int) -> None:
    stack, fid = FrameStack(), 1
    for _ in range(episodes):
        obs = {"pixels": stack.reset(frame_for(fid)), "joints": joints_for(fid)}
        fid += 1
        for t in range(length):
            nxt = {"pixels": stack.push(frame_for(fid)), "joints": joints_for(fid)}
            buffer.add(obs, 0, 0.0, nxt, False, t == length - 1)
            obs = nxt
            fid += 1


@pytest.fixture()
def env():
    env = ReachEnv(robot="puma560", joint_input=True, action_set="fine")
    yield env
    env.close()


def test_the_env_observes_pixels_and_normalised_joint_angles(env):
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    desc = env.description
    joints = list(desc.policy_joints)
    expected = 2 * (desc.home[joints] - desc.lower[joints]) / (desc.upper[joints] - desc.lower[joints]) - 1
    np.testing.assert_allclose(obs["joints"], expected, atol=1e-6)
    moved, *_ = env.step(0)  # +5 deg on the first policy joint
    step = np.deg2rad(5.0) * 2 / (desc.upper[joints[0]] - desc.lower[joints[0]])
    np.testing.assert_allclose(moved["joints"][0] - obs["joints"][0], step, atol=1e-5)
    np.testing.assert_allclose(moved["joints"][1:], obs["joints"][1:], atol=1e-6)


def test_a_pixel_env_keeps_its_array_observation():
    env = ReachEnv(robot="puma560")
    try:
        obs, _ = env.reset(seed=0)
        assert isinstance(obs, np.ndarray) and obs.shape == (4, 84, 84)
    finally:
        env.close()


def test_replay_samples_the_joints_of_obs_and_of_next_obs():
    buffer = ReplayBuffer(500, n_step=2, gamma=0.9, rng=1, joint_dim=JOINTS)
    fill(buffer, episodes=3, length=20)
    batch = buffer.sample(64)
    newest = batch.obs[:, -1, 0, 0].numpy()
    next_newest = batch.next_obs[:, -1, 0, 0].numpy()
    np.testing.assert_array_equal(batch.joints.numpy(), np.stack([joints_for(int(i)) for i in newest]))
    np.testing.assert_array_equal(batch.next_joints.numpy(), np.stack([joints_for(int(i)) for i in next_newest]))


def test_replay_state_round_trip_keeps_the_joints():
    buffer = ReplayBuffer(500, n_step=1, gamma=0.9, rng=1, joint_dim=JOINTS)
    fill(buffer, episodes=2, length=10)
    restored = ReplayBuffer.from_state_dict(buffer.state_dict())
    assert restored.joint_dim == JOINTS
    np.testing.assert_array_equal(restored.joints, buffer.joints)


def test_a_joint_buffer_refuses_pixel_only_or_malformed_observations():
    buffer = ReplayBuffer(300, n_step=1, gamma=0.9, rng=0, joint_dim=JOINTS)
    stack = FrameStack()
    obs, nxt = stack.reset(frame_for(1)), stack.push(frame_for(2))
    with pytest.raises(ObservationError, match="joint angles"):
        buffer.add(obs, 0, 0.0, nxt, False, False)
    with pytest.raises(ObservationError, match="finite"):
        buffer.add({"pixels": obs, "joints": [0.0, np.nan, 0.0]}, 0, 0.0,
                   {"pixels": nxt, "joints": joints_for(2)}, False, False)
    pixel_buffer = ReplayBuffer(300, n_step=1, gamma=0.9, rng=0)
    with pytest.raises(ObservationError, match="pixels only"):
        pixel_buffer.add({"pixels": obs, "joints": joints_for(1)}, 0, 0.0, {"pixels": nxt, "joints": joints_for(2)},
                         False, False)


@pytest.mark.parametrize("name", ["drl1", "drl2"])
def test_the_q_values_of_a_joint_network_depend_on_the_joints(name):
    torch.manual_seed(0)
    net = get_network(name, 6, joint_dim=JOINTS)
    pixels = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    q_a = net(pixels, joints=torch.zeros(2, JOINTS))
    q_b = net(pixels, joints=torch.ones(2, JOINTS))
    assert q_a.shape == (2, 6) and not torch.allclose(q_a, q_b)
    with pytest.raises(ConfigError, match="takes 3 joint angles"):
        net(pixels)


def test_a_pixel_network_has_table1_shapes_and_refuses_joints():
    net = get_network("drl1", 6)
    assert net.hidden[1].in_features == 9 * 9 * 64  # the paper's fc input, unchanged
    with pytest.raises(ConfigError, match="no joint input"):
        net(torch.zeros(1, 4, 84, 84, dtype=torch.uint8), joints=torch.zeros(1, JOINTS))


def test_an_agent_with_joint_input_acts_and_learns_from_dict_observations():
    config = dataclasses.replace(get_preset("fast"), learning_starts=20, batch_size=8, replay_capacity=500,
                                 num_threads=1, aux_weight=0.0)
    agent = DQNAgent(config, 6, seed=0, joint_dim=JOINTS)
    fill(agent.replay, episodes=2, length=30)
    stats = agent.update()
    assert np.isfinite(stats["loss"])
    obs = {"pixels": FrameStack().reset(frame_for(3)), "joints": joints_for(3)}
    assert 0 <= agent.act(obs, 0, greedy=True) < 6
    with pytest.raises(ObservationError, match="also reads 3 joint angles"):
        agent.act(obs["pixels"], 0, greedy=True)


def test_a_training_state_of_another_joint_input_is_refused():
    config = dataclasses.replace(get_preset("fast"), learning_starts=20, replay_capacity=500, num_threads=1,
                                 aux_weight=0.0)
    state = DQNAgent(config, 6, seed=0, joint_dim=JOINTS).training_state()
    with pytest.raises(PolicyError, match="joint input"):
        DQNAgent(config, 6, seed=0).load_training_state(state)


def test_split_observation_gives_a_batch_of_pixels_and_joints():
    pixels, joints = split_observation({"pixels": np.zeros((4, 84, 84), np.uint8), "joints": [0.1, 0.2, 0.3]}, 3)
    assert pixels.shape == (1, 4, 84, 84) and joints.shape == (1, 3) and joints.dtype == np.float32


@pytest.fixture(scope="module")
def joint_run(tmp_path_factory, tiny_training):
    out = tmp_path_factory.mktemp("joint") / "run"
    result, _ = tiny_training.train(out, joint_input=True)
    return out, result


def test_a_joint_input_run_records_it_in_its_policy_files(joint_run):
    out, result = joint_run
    assert result.env_steps == 300
    checkpoint = load_checkpoint(out / "checkpoints" / "latest.pt")
    assert checkpoint.metadata.joint_dim == JOINTS
    policy = checkpoint_policy(checkpoint, threads=1)
    obs = {"pixels": np.zeros((4, 84, 84), np.uint8), "joints": np.zeros(JOINTS, np.float32)}
    assert 0 <= policy.act(obs) < checkpoint.metadata.n_actions
    with pytest.raises(ObservationError, match="joint angles"):
        policy.act(obs["pixels"])


def test_eval_and_mock_can_deploy_feed_a_joint_input_policy_its_joints(joint_run, tmp_path, capsys):
    out, _ = joint_run
    assert main(["eval", "--policy", str(out), "--robot", "puma560", "--targets", "fixed", "--episodes", "1",
                 "--record", "0", "--json", "--out", str(tmp_path / "eval")]) == 0
    evaluated = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert evaluated["episodes"] == 1
    assert main(["deploy", "--policy", str(out), "--backend", "can", "--mock", "--episodes", "1", "--record", "0",
                 "--json", "--out", str(tmp_path / "deploy")]) == 0
    deployed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert deployed["episodes"] == 1 and not deployed["faulted"]


def test_joint_angles_keep_float32_precision_under_bf16_autocast():
    torch.manual_seed(0)
    net = get_network("drl1", 6, joint_dim=JOINTS)
    pixels = torch.randint(0, 256, (1, 4, 84, 84), dtype=torch.uint8)
    near_limit = torch.full((1, JOINTS), 0.9885)
    nudged = near_limit + 0.001  # both round to the same bfloat16 (resolution 2^-8 here): ~0.3 deg on the Puma's J1
    assert torch.equal(near_limit.bfloat16(), nudged.bfloat16())
    assert not torch.equal(net(pixels, True, near_limit), net(pixels, True, nudged))


class RecordingNetwork(torch.nn.Module):
    """Wraps a network and records the joints each call receives."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.seen = inner, []

    def q_of_pixels(self, pixels, bf16_autocast=False, joints=None):
        self.seen.append(joints)
        return self.inner.q_of_pixels(pixels, bf16_autocast, joints)


def test_the_td_target_reads_the_next_observations_joints():
    config = dataclasses.replace(get_preset("fast"), learning_starts=20, batch_size=8, replay_capacity=500,
                                 num_threads=1, aux_weight=0.0, augment_shift_px=0)
    agent = DQNAgent(config, 6, seed=0, joint_dim=JOINTS)
    fill(agent.replay, episodes=2, length=30)
    batch = agent.replay.sample(8)
    agent.target = RecordingNetwork(agent.target)
    agent._loss(batch)
    [seen] = agent.target.seen
    assert torch.equal(seen, batch.next_joints) and not torch.equal(seen, batch.joints)


def test_a_one_argument_network_factory_still_registers_and_refuses_joint_input():
    from policies.networks import _drl1, register_network

    register_network("pixels-only-test", lambda n_actions: _drl1(n_actions))
    assert get_network("pixels-only-test", 6).n_actions == 6
    with pytest.raises(ConfigError, match="cannot take joint input"):
        get_network("pixels-only-test", 6, joint_dim=JOINTS)
