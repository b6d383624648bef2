"""The auxiliary loss: per-frame aux vectors in replay, the aux head in the agent and the trainer's target."""

import dataclasses

import numpy as np
import pytest

from policies.agent import DQNAgent
from policies.errors import ConfigError, ReplayError
from policies.observation import FrameStack, Observation
from policies.presets import get_preset
from policies.replay import ReplayBuffer
from policies.runtime import RuntimeConfig
from reach_stack.train import AUX_SCALE_M, aux_target

RUNTIME = RuntimeConfig(threads=1, precision="fp32")
"""How the agents of these tests compute."""


def frame_for(i: int) -> np.ndarray:
    """A frame whose pixels all equal `i` (mod 256)."""
    return np.full((84, 84), i % 256, np.uint8)


def aux_for(i: int) -> np.ndarray:
    """The aux vector stored with frame `i`: a function of the frame, so a sample can be checked."""
    return np.array([i, -i, 0.5 * i], np.float32)


def fill(buffer: ReplayBuffer, episodes: int, length: int, start: int = 1) -> int:
    """Insert `episodes` episodes of `length` steps with frame ids start, start + 1, ...; next id."""
    stack, fid = FrameStack(), start
    for _ in range(episodes):
        obs, aux = stack.reset(frame_for(fid)), aux_for(fid)
        fid += 1
        for t in range(length):
            nxt, aux_next = stack.push(frame_for(fid)), aux_for(fid)
            buffer.add(Observation(obs), 0, 0.0, Observation(nxt), False, t == length - 1, aux_obs=aux,
                       aux_next=aux_next)
            obs, aux = nxt, aux_next
            fid += 1
    return fid


def test_sampled_aux_is_the_one_stored_with_the_observations_newest_frame() -> None:
    buffer = ReplayBuffer(500, n_step=3, gamma=0.9, rng=1, aux_dim=3)
    fill(buffer, episodes=4, length=20)
    batch = buffer.sample(64)
    newest = batch.obs[:, -1, 0, 0].numpy().astype(np.float32)
    assert batch.aux is not None and batch.aux.shape == (64, 3)
    np.testing.assert_array_equal(batch.aux.numpy(), np.stack([aux_for(int(i)) for i in newest]))


def test_a_buffer_without_aux_samples_none_and_ignores_given_vectors() -> None:
    buffer = ReplayBuffer(300, n_step=1, gamma=0.9, rng=0)
    fill(buffer, episodes=2, length=10)
    assert buffer.sample(8).aux is None


def test_an_aux_buffer_refuses_a_missing_or_malformed_vector() -> None:
    buffer = ReplayBuffer(300, n_step=1, gamma=0.9, rng=0, aux_dim=3)
    stack = FrameStack()
    obs = stack.reset(frame_for(1))
    nxt = stack.push(frame_for(2))
    with pytest.raises(ReplayError, match="pass aux_obs and aux_next"):
        buffer.add(Observation(obs), 0, 0.0, Observation(nxt), False, False)
    with pytest.raises(ReplayError, match="3 finite values"):
        buffer.add(Observation(obs), 0, 0.0, Observation(nxt), False, False, aux_obs=aux_for(1),
                   aux_next=[1.0, np.nan, 0.0])
    with pytest.raises(ConfigError, match="aux_dim"):
        ReplayBuffer(300, aux_dim=-1)


def test_replay_state_round_trip_keeps_the_aux_vectors() -> None:
    buffer = ReplayBuffer(400, n_step=2, gamma=0.9, rng=3, aux_dim=3)
    fill(buffer, episodes=3, length=15)
    restored = ReplayBuffer.from_state_dict(buffer.state_dict())
    assert restored.aux_dim == 3
    np.testing.assert_array_equal(restored.aux, buffer.aux)
    assert restored.memory_report()["bytes_per_transition"] > ReplayBuffer(400).memory_report()[
        "bytes_per_transition"]


def small_config(**overrides):
    """The fast preset, small, without the auxiliary loss unless `overrides` turn it on."""
    return dataclasses.replace(get_preset("fast"), learning_starts=32, batch_size=16, replay_capacity=2000,
                               augment_shift_px=0,
                               **{"aux_weight": 0.0, **overrides})


def test_aux_weight_without_an_aux_vector_is_refused() -> None:
    with pytest.raises(ConfigError, match="aux_dim"):
        DQNAgent(small_config(aux_weight=1.0), 6, runtime=RUNTIME)
    with pytest.raises(ConfigError, match="aux_weight"):
        small_config(aux_weight=-0.5)


def test_the_aux_head_learns_its_target_and_stays_out_of_the_policy_weights() -> None:
    agent = DQNAgent(small_config(aux_weight=1.0, lr=1e-3), 6, seed=0, aux_dim=3, runtime=RUNTIME)
    # the aux vector is a function of the frame: the head can learn it, so its loss must fall
    stack, fid = FrameStack(), 1
    rng = np.random.default_rng(0)
    for _ in range(8):
        fid = int(rng.integers(0, 200))
        obs, aux = stack.reset(frame_for(fid)), aux_for(fid) / 100
        for t in range(25):
            fid = int(rng.integers(0, 200))
            nxt, aux_next = stack.push(frame_for(fid)), aux_for(fid) / 100
            agent.replay.add(Observation(obs), 0, 0.0, Observation(nxt), False, t == 24, aux_obs=aux,
                             aux_next=aux_next)
            obs, aux = nxt, aux_next
    first = np.mean([agent.update()["aux_loss"] for _ in range(5)])
    for _ in range(150):
        agent.update()
    last = np.mean([agent.update()["aux_loss"] for _ in range(5)])
    assert last < 0.3 * first
    assert not any(key.startswith("aux") for key in agent.online.state_dict())
    state = agent.training_state()
    other = DQNAgent(small_config(aux_weight=1.0, lr=1e-3), 6, seed=5, aux_dim=3, runtime=RUNTIME)
    other.load_training_state(state)
    for a, b in zip(agent.aux_head.parameters(), other.aux_head.parameters(), strict=True):
        assert np.array_equal(a.detach().numpy(), b.detach().numpy())


def test_the_trainers_aux_target_is_the_target_offset_from_the_tool_in_decimetres() -> None:
    info = {"target_m": np.array([0.5, 0.1, 0.3]), "ee_position_m": np.array([0.4, 0.2, 0.3])}
    np.testing.assert_allclose(aux_target(info), np.array([0.1, -0.1, 0.0]) / AUX_SCALE_M)


def test_a_run_with_the_aux_loss_stores_offsets_resumes_and_ships_pixel_only_weights(tiny_training, tmp_path):
    from policies.checkpoint import load_checkpoint, load_replay
    from policies.networks import get_network
    from reach_stack.train import Trainer

    out = tmp_path / "run"
    agent = {**tiny_training.agent, "aux_weight": 1.0}
    trainer = Trainer(tiny_training.config(steps=150), out, agent_overrides=agent,
                      runtime=tiny_training.runtime, progress=False)
    try:
        trainer.run_training()
        replay = trainer.agent.replay
        # every stored frame's aux is the scene's offset: never zero for a fixed target away from home
        stored = replay.aux[0, :min(int(replay._count[0]), replay.slots)]
        assert np.all(np.linalg.norm(stored, axis=1) > 0)
    finally:
        trainer.close()
    assert load_replay(out / "state" / "replay-150.npz").aux_dim == 3
    resumed = Trainer(tiny_training.config(steps=200), out, resume=True, progress=False)
    try:
        assert resumed.run_training().env_steps == 200
    finally:
        resumed.close()
    checkpoint = load_checkpoint(out / "checkpoints" / "latest.pt")
    # the shipped weights load into the plain network: deploy and eval need no aux head
    get_network(checkpoint.metadata.network, checkpoint.metadata.n_actions).load_state_dict(checkpoint.weights)


def test_a_training_state_saved_before_a_new_config_field_still_resumes() -> None:
    agent = DQNAgent(small_config(), 6, seed=0, runtime=RUNTIME)
    state = agent.training_state()
    del state["config"]["aux_weight"]  # as written by a version without the field
    DQNAgent(small_config(), 6, seed=1, runtime=RUNTIME).load_training_state(state)


def test_a_replay_without_aux_vectors_is_refused_for_an_aux_agent() -> None:
    from policies.errors import PolicyError

    plain = DQNAgent(small_config(), 6, seed=0, runtime=RUNTIME)
    agent = DQNAgent(small_config(aux_weight=1.0), 6, seed=0, aux_dim=3, runtime=RUNTIME)
    state = agent.training_state()
    agent.replay = plain.replay  # what resuming with an old replay file would do
    with pytest.raises(PolicyError, match="aux vectors"):
        agent.load_training_state(state)
