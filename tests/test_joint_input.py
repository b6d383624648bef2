"""Joint-angle input beside the pixels: the env's observation spec and its gymnasium form, the typed
observation, replay, network, agent, policy files, and a joint-input policy through train -> eval -> deploy on
the mock CAN arm."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from policies.agent import DQNAgent
from policies.checkpoint import load_checkpoint
from policies.errors import ConfigError, ObservationError, PolicyError
from policies.networks import get_network
from policies.observation import (
    OBSERVATION_SPEC,
    FrameStack,
    Observation,
    ObservationBatch,
    ObservationSpec,
)
from policies.presets import get_preset
from policies.replay import ReplayBuffer
from policies.runtime import RuntimeConfig
from reach_stack.cli import main
from reach_stack.env import ReachEnv
from reach_stack.policy_files import checkpoint_policy, pretrained_path

RUNTIME = RuntimeConfig(threads=1)
"""How the agents of these tests compute."""

JOINTS = 3
SPEC = ObservationSpec(joints=JOINTS)


def frame_for(i: int) -> np.ndarray:
    return np.full((84, 84), i % 256, np.uint8)


def joints_for(i: int) -> np.ndarray:
    """The joint vector stored with frame `i` (a function of it, so a sample can be checked)."""
    return np.array([i / 1000, -i / 1000, 0.5], np.float32)


def fill(buffer: ReplayBuffer, episodes: int, length: int) -> None:
    stack, fid = FrameStack(), 1
    for _ in range(episodes):
        obs = Observation(stack.reset(frame_for(fid)), joints_for(fid))
        fid += 1
        for t in range(length):
            nxt = Observation(stack.push(frame_for(fid)), joints_for(fid))
            buffer.add(obs, 0, 0.0, nxt, False, t == length - 1)
            obs = nxt
            fid += 1


@pytest.fixture()
def env():
    env = ReachEnv(robot="puma560", joint_input=True, action_set="fine")
    yield env
    env.close()


def test_the_env_observes_pixels_and_normalised_joint_angles(env):
    assert env.observation_spec == SPEC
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
        assert env.observation_spec == OBSERVATION_SPEC
        obs, _ = env.reset(seed=0)
        assert isinstance(obs, np.ndarray) and obs.shape == (4, 84, 84)
        typed = Observation.from_gym(obs)
        assert typed.joints is None and typed.pixels is obs
        assert env.observation_spec.batch(typed).pixels.shape == (1, 4, 84, 84)
    finally:
        env.close()


def test_the_gymnasium_form_of_an_observation_round_trips(env):
    obs, _ = env.reset(seed=0)
    typed = Observation.from_gym(obs)
    np.testing.assert_array_equal(typed.pixels, obs["pixels"])
    np.testing.assert_array_equal(typed.joints, obs["joints"])
    back = typed.to_gym()
    assert env.observation_space.contains(back) and set(back) == {"pixels", "joints"}
    with pytest.raises(ObservationError, match="pixel array or a"):
        Observation.from_gym({"pixels": obs["pixels"]})


def test_the_spec_round_trips_through_its_plain_form_and_refuses_bad_tables():
    assert ObservationSpec.from_dict(SPEC.to_dict()) == SPEC
    assert "joints" not in OBSERVATION_SPEC.to_dict()  # a pixel-only table is frames, height, width, dtype, color
    assert ObservationSpec.from_dict(OBSERVATION_SPEC.to_dict()) == OBSERVATION_SPEC
    assert ObservationSpec.from_dict({**OBSERVATION_SPEC.to_dict(), "joints": 0}) == OBSERVATION_SPEC
    with pytest.raises(ObservationError, match="unknown: colour"):
        ObservationSpec.from_dict({"colour": "red"})
    with pytest.raises(ObservationError, match="joints must be a count"):
        ObservationSpec(joints=-3)
    with pytest.raises(ObservationError, match="frames, height and width"):
        ObservationSpec(frames=0)


def test_a_spec_refuses_what_is_not_a_typed_observation():
    pixels = np.zeros((4, 84, 84), np.uint8)
    with pytest.raises(ObservationError, match="Observation.from_gym"):
        SPEC.batch({"pixels": pixels, "joints": np.zeros(JOINTS, np.float32)})
    with pytest.raises(ObservationError, match="Observation.from_gym"):
        OBSERVATION_SPEC.batch(pixels)


def test_replay_samples_the_joints_of_obs_and_of_next_obs():
    buffer = ReplayBuffer(500, n_step=2, gamma=0.9, rng=1, spec=SPEC)
    fill(buffer, episodes=3, length=20)
    batch = buffer.sample(64)
    newest = batch.obs[:, -1, 0, 0].numpy()
    next_newest = batch.next_obs[:, -1, 0, 0].numpy()
    np.testing.assert_array_equal(batch.joints.numpy(), np.stack([joints_for(int(i)) for i in newest]))
    np.testing.assert_array_equal(batch.next_joints.numpy(), np.stack([joints_for(int(i)) for i in next_newest]))


def test_replay_state_round_trip_keeps_the_joints():
    buffer = ReplayBuffer(500, n_step=1, gamma=0.9, rng=1, spec=SPEC)
    fill(buffer, episodes=2, length=10)
    restored = ReplayBuffer.from_state_dict(buffer.state_dict())
    assert restored.spec == SPEC
    np.testing.assert_array_equal(restored.joints, buffer.joints)


def test_a_replay_state_that_counts_its_joints_as_joint_dim_still_loads():
    buffer = ReplayBuffer(500, n_step=1, gamma=0.9, rng=1, spec=SPEC)
    fill(buffer, episodes=2, length=10)
    state = buffer.state_dict()
    settings = json.loads(str(state["settings"]))
    settings["spec"] = OBSERVATION_SPEC.to_dict()
    settings["joint_dim"] = JOINTS
    restored = ReplayBuffer.from_state_dict({**state, "settings": np.array(json.dumps(settings))})
    assert restored.spec == SPEC
    np.testing.assert_array_equal(restored.joints, buffer.joints)


def test_a_joint_buffer_refuses_pixel_only_or_malformed_observations():
    buffer = ReplayBuffer(300, n_step=1, gamma=0.9, rng=0, spec=SPEC)
    stack = FrameStack()
    obs, nxt = stack.reset(frame_for(1)), stack.push(frame_for(2))
    with pytest.raises(ObservationError, match="also reads 3 joint angles"):
        buffer.add(Observation(obs), 0, 0.0, Observation(nxt), False, False)
    with pytest.raises(ObservationError, match="finite"):
        buffer.add(Observation(obs, np.array([0.0, np.nan, 0.0])), 0, 0.0, Observation(nxt, joints_for(2)),
                   False, False)
    pixel_buffer = ReplayBuffer(300, n_step=1, gamma=0.9, rng=0)
    with pytest.raises(ObservationError, match="pixels only"):
        pixel_buffer.add(Observation(obs, joints_for(1)), 0, 0.0, Observation(nxt, joints_for(2)), False, False)


@pytest.mark.parametrize("name", ["drl1", "drl2"])
def test_the_q_values_of_a_joint_network_depend_on_the_joints(name):
    torch.manual_seed(0)
    net = get_network(name, 6, SPEC)
    assert net.spec == SPEC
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


def test_an_agent_with_joint_input_acts_and_learns_from_typed_observations():
    config = dataclasses.replace(get_preset("fast"), learning_starts=20, batch_size=8, replay_capacity=500,
                                 aux_weight=0.0)
    agent = DQNAgent(config, 6, seed=0, observation=SPEC, runtime=RUNTIME)
    assert agent.replay.spec == SPEC and agent.online.spec == SPEC
    fill(agent.replay, episodes=2, length=30)
    stats = agent.update()
    assert np.isfinite(stats["loss"])
    obs = Observation(FrameStack().reset(frame_for(3)), joints_for(3))
    assert 0 <= agent.act(obs, 0, greedy=True) < 6
    batch = ObservationBatch.stack([obs, Observation(obs.pixels, -joints_for(3))])
    np.testing.assert_array_equal(agent.act_batch(batch, 0, greedy=True), agent.q_values(batch).argmax(1))
    with pytest.raises(ObservationError, match="also reads 3 joint angles"):
        agent.act(Observation(obs.pixels), 0, greedy=True)


def test_a_training_state_of_another_joint_input_is_refused():
    config = dataclasses.replace(get_preset("fast"), learning_starts=20, replay_capacity=500, aux_weight=0.0)
    state = DQNAgent(config, 6, seed=0, observation=SPEC, runtime=RUNTIME).training_state()
    assert ObservationSpec.from_dict(state["observation"]) == SPEC
    with pytest.raises(PolicyError, match="training state observes .*joints=3"):
        DQNAgent(config, 6, seed=0, runtime=RUNTIME).load_training_state(state)
    counted = {k: v for k, v in state.items() if k != "observation"}  # a state that counts its joints instead
    with pytest.raises(PolicyError, match="training state observes .*joints=3"):
        DQNAgent(config, 6, seed=0, runtime=RUNTIME).load_training_state({**counted, "joint_dim": JOINTS})
    resumed = DQNAgent(config, 6, seed=1, observation=SPEC, runtime=RUNTIME)
    resumed.load_training_state({**counted, "joint_dim": JOINTS})
    assert all(torch.equal(v, state["online"][k]) for k, v in resumed.online.state_dict().items())


def test_a_spec_checks_a_batch_of_pixels_and_joints():
    batch = SPEC.batch(Observation(np.zeros((4, 84, 84), np.uint8), np.array([0.1, 0.2, 0.3])))
    assert batch.pixels.shape == (1, 4, 84, 84) and batch.joints.shape == (1, 3) and batch.joints.dtype == np.float32
    with pytest.raises(ObservationError, match="3 finite values"):
        SPEC.batch(Observation(np.zeros((4, 84, 84), np.uint8), np.zeros(2, np.float32)))
    with pytest.raises(ObservationError, match="a batch is an ObservationBatch"):
        OBSERVATION_SPEC.batch(Observation(np.zeros((2, 4, 84, 84), np.uint8)))


@pytest.fixture(scope="module")
def joint_run(tmp_path_factory, tiny_training):
    """A tiny joint-input run of 150 steps trained to a 5 m success threshold: with the oracle's ends, each of its
    deployed episodes succeeds after one step (the untrained policy would otherwise walk the mock arm to the step
    limit)."""
    out = tmp_path_factory.mktemp("joint") / "run"
    result, _ = tiny_training.train(out, steps=150, joint_input=True, success_threshold_m=5.0)
    return out, result


def test_a_joint_input_run_records_it_in_its_policy_files(joint_run):
    out, result = joint_run
    assert result.env_steps == 150
    checkpoint = load_checkpoint(out / "checkpoints" / "latest.pt")
    assert checkpoint.metadata.observation == SPEC
    assert json.loads((out / "config.json").read_text())["metadata"]["observation"] == SPEC.to_dict()
    policy = checkpoint_policy(checkpoint, threads=1)
    obs = Observation(np.zeros((4, 84, 84), np.uint8), np.zeros(JOINTS, np.float32))
    assert 0 <= policy.act(obs) < checkpoint.metadata.n_actions
    with pytest.raises(ObservationError, match="joint angles"):
        policy.act(Observation(obs.pixels))


def test_eval_and_mock_can_deploy_feed_a_joint_input_policy_its_joints(joint_run, tmp_path, capsys):
    out, _ = joint_run
    assert main(["eval", "--policy", str(out), "--robot", "puma560", "--targets", "fixed", "--episodes", "1",
                 "--record", "0", "--json", "--out", str(tmp_path / "eval")]) == 0
    evaluated = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert evaluated["episodes"] == 1
    assert main(["deploy", "--policy", str(out), "--backend", "can", "--mock", "--episodes", "1", "--record", "0",
                 "--oracle-stop", "--json", "--out", str(tmp_path / "deploy")]) == 0
    deployed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert deployed["episodes"] == 1 and not deployed["faulted"]
    # the policy acted on its joints (a policy not fed them raises): its first step ended the episode, by its own
    # stop or by the oracle (every pose is within the 5 m threshold)
    assert deployed["stops"]["policy"] + deployed["stops"]["oracle"] == 1 and deployed["steps_to_stop_mean"] == 1, (
        json.dumps(deployed)[:1500])


def test_joint_angles_keep_float32_precision_under_bf16_autocast():
    torch.manual_seed(0)
    net = get_network("drl1", 6, SPEC)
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
                                 aux_weight=0.0, augment_shift_px=0)
    agent = DQNAgent(config, 6, seed=0, observation=SPEC, runtime=RUNTIME)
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
    with pytest.raises(ConfigError, match="reads the paper's observation only"):
        get_network("pixels-only-test", 6, SPEC)


@pytest.mark.parametrize("robot", ["puma560", "rv6sl"])
def test_the_shipped_policies_give_their_spec_from_the_observation_table_they_store(robot):
    path = pretrained_path(robot)
    stored = torch.load(path, map_location="cpu", weights_only=True)["metadata"]["observation"]
    checkpoint = load_checkpoint(path)
    shipped = ObservationSpec(joints=3, zoom=4.0)  # the shipped files read their joints beside a zoomed view
    assert checkpoint.metadata.observation == ObservationSpec.from_dict(stored) == shipped
    assert checkpoint.build_network().spec == shipped
