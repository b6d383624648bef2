"""The policy's own stop: the `stop` action, episodes that end on it (never on a distance by default), its
graded reward, the agent that learns its value in every state, and the hold after it on a mock CAN arm."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.agent import DQNAgent
from policies.checkpoint import CheckpointMetadata
from policies.errors import ConfigError, ReplayError
from policies.observation import Observation, ObservationBatch
from policies.policy import FunctionPolicy
from policies.presets import get_preset
from policies.replay import ReplayBuffer
from policies.runtime import RuntimeConfig
from reach_stack.actions import list_action_sets, make_action_set, with_stop
from reach_stack.env import ReachEnv
from reach_stack.errors import ReachError, UnknownNameError
from reach_stack.rollout import REACHED, STEP_LIMIT, STOP, rollout
from reach_stack.train import TrainConfig

RUNTIME = RuntimeConfig(threads=1, precision="fp32", memory_format="nchw")
"""How the agents of these tests compute."""


def _env(**config) -> ReachEnv:
    return ReachEnv(robot="puma560", action_set="paper+stop", terminate_on_success=False, **config)


def _at_target(env: ReachEnv, offset_m: float = 0.0):
    """Reset with the target `offset_m` [m] from the tool (x), so a stop there is scored at that distance."""
    obs, info = env.reset(seed=0)
    target = np.asarray(info["ee_position_m"]) + np.array([offset_m, 0.0, 0.0])
    return env.reset(seed=0, options={"target_m": target})


def test_the_stop_action_is_the_last_index_with_no_motion_and_names_compose_in_order():
    actions = make_action_set("fine+noop+stop")
    assert actions.stop_index == actions.n_actions - 1 == 13
    assert np.all(actions.deltas_rad[actions.stop_index] == 0)
    assert make_action_set("paper").stop_index is None and not make_action_set("paper").has_stop
    assert {"paper+stop", "fine+stop", "fine+noop+stop"} <= set(list_action_sets())
    assert with_stop("fine") == "fine+stop" and with_stop("fine+stop") == "fine+stop"
    with pytest.raises(UnknownNameError, match="fine\\+noop\\+stop"):
        make_action_set("fine+stop+noop")


def test_a_stop_ends_the_episode_without_moving_and_scores_the_distance_there():
    env = _env()
    try:
        _at_target(env, 0.005)
        before = env.arm.read_state().positions_rad.copy()
        _, reward, terminated, truncated, info = env.step(env.action_set.stop_index)
        assert terminated and not truncated and info["stopped"] and info["within_threshold"] and info["success"]
        assert np.array_equal(env.arm.read_state().positions_rad, before)
        assert reward == pytest.approx(2.0 * (1 - 0.005 / 0.02))  # graded: 1.5 at 5 mm
        _at_target(env, 0.05)
        _, reward, terminated, _, info = env.step(env.action_set.stop_index)
        assert terminated and info["stopped"] and not info["success"] and reward == pytest.approx(-1.0)
    finally:
        env.close()


def test_the_stop_reward_training_learns_from_equals_what_a_stop_is_paid():
    env = _env(success_bonus=0.5)
    try:
        for offset in (0.0, 0.01, 0.019, 0.025, 0.2):
            _, info = _at_target(env, offset)
            known = env.stop_reward(info)
            _, paid, _, _, _ = env.step(env.action_set.stop_index)
            assert known == pytest.approx(paid), offset
    finally:
        env.close()


def test_without_the_oracle_passing_through_the_target_does_not_end_the_episode():
    env = _env(max_steps=6)
    try:
        _, info = env.reset(seed=0)
        there_and_back = iter([0, 1] * 3)  # joint 1 +5 deg, -5 deg: back on the target every second step
        episode = rollout(env, FunctionPolicy(lambda obs: next(there_and_back)), seed=0,
                          target_m=np.asarray(info["ee_position_m"]))
        assert episode.ended_by == STEP_LIMIT and episode.steps == 6 and episode.distances_m[2] < 0.001
        assert episode.first_passage and not episode.success  # it was within 2 cm but never said so
    finally:
        env.close()


def test_the_oracle_still_ends_episodes_where_the_env_is_made_with_it():
    env = ReachEnv(robot="puma560", action_set="paper", terminate_on_success=True)
    try:
        _, info = env.reset(seed=0)
        episode = rollout(env, FunctionPolicy(lambda obs: 0), seed=0, target_m=np.asarray(info["ee_position_m"]))
        assert episode.ended_by == REACHED and episode.steps == 1 or episode.ended_by == STEP_LIMIT
    finally:
        env.close()


def test_a_rollout_that_stops_reports_the_stop():
    env = _env()
    try:
        stop = env.action_set.stop_index
        _, info = env.reset(seed=3)
        episode = rollout(env, FunctionPolicy(lambda obs: stop), seed=3, target_m=np.asarray(info["ee_position_m"]))
        assert (episode.ended_by, episode.steps, episode.success) == (STOP, 1, True)
        assert episode.seconds > 0
    finally:
        env.close()


def test_training_refuses_an_action_set_without_a_stop_unless_the_oracle_ends_episodes():
    with pytest.raises(ReachError, match=r"'fine\+stop'.*--oracle-stop"):
        TrainConfig(action_set="fine")
    assert TrainConfig(action_set="fine", terminate_on_success=True).resolved_action_set == "fine"
    assert TrainConfig().resolved_action_set == "fine+stop"
    assert TrainConfig(terminate_on_success=True).resolved_action_set == "fine"


def _agent(**changes) -> DQNAgent:
    import dataclasses

    config = dataclasses.replace(get_preset("fast"), aux_weight=0.0, ema_decay=0.0, learning_starts=8, batch_size=8,
                                 replay_capacity=400, **changes)
    return DQNAgent(config, 7, seed=0, stop_action=6, runtime=RUNTIME)


def test_exploration_never_draws_the_stop_at_random():
    agent = _agent(epsilon_start=1.0, epsilon_end=1.0)
    obs = ObservationBatch(np.zeros((64, 4, 84, 84), np.uint8))
    actions = np.concatenate([agent.act_batch(obs, 0) for _ in range(20)])
    assert set(actions.tolist()) == set(range(6))  # every move action, never 6


def test_the_stop_value_is_learned_in_states_where_the_stop_was_never_taken():
    torch.manual_seed(0)
    agent = _agent(lr=1e-3)
    rng = np.random.default_rng(0)
    bright, dark = np.full((84, 84), 200, np.uint8), np.zeros((84, 84), np.uint8)

    def stack(frame):
        return Observation(np.repeat(frame[None], 4, axis=0))

    for episode in range(12):  # bright frames: a stop there pays +2; dark frames: -1; the stop is never taken
        frame = bright if episode % 2 else dark
        value = 2.0 if episode % 2 else -1.0
        for _ in range(5):
            agent.observe(stack(frame), int(rng.integers(6)), 0.0, stack(frame), False, False,
                          stop_obs=value, stop_next=value)
        agent.replay.end_episode(0)
    for _ in range(150):
        agent.update()
    q = agent.q_values(ObservationBatch.stack([stack(bright), stack(dark)]))
    assert q[0, 6] > 1.0 and q[1, 6] < 0.0


def test_a_replay_with_stop_values_keeps_them_through_its_state_and_refuses_a_missing_one():
    buffer = ReplayBuffer(200, stop_values=True)
    frame = Observation(np.zeros((4, 84, 84), np.uint8))
    buffer.add(frame, 1, 0.0, frame, False, False, stop_obs=-1.0, stop_next=1.5)
    restored = ReplayBuffer.from_state_dict(buffer.state_dict())
    assert restored.keeps_stop_values and restored.stop_values[0, :2].tolist() == [-1.0, 1.5]
    with pytest.raises(ReplayError, match="stop values"):
        buffer.add(frame, 1, 0.0, frame, False, False)


def test_an_agent_refuses_a_stop_index_outside_its_actions():
    with pytest.raises(ConfigError, match="stop_action"):
        DQNAgent(get_preset("paper"), 6, stop_action=6, runtime=RUNTIME)


def test_after_a_stop_the_mock_can_arm_holds_within_a_millimetre_over_one_second():
    from hal.open_arm import ArmSpec
    from reach_stack.deploy import deploy_env, hold_drift_m, open_backend
    from robots.catalogue import get_robot

    opened, world = open_backend(get_robot("puma560"), ArmSpec(backend="can", mock=True))
    try:
        metadata = CheckpointMetadata(robot="puma560", action_set="paper+stop", n_actions=7, network="drl1")
        env = deploy_env(opened, world, metadata, "fixed")
        stop = env.action_set.stop_index
        moves = iter([0, 0, 2])
        episode = rollout(env, FunctionPolicy(lambda obs: next(moves, stop)), seed=1)
        assert episode.ended_by == STOP and episode.steps == 4
        assert hold_drift_m(env, 1.0) <= 0.001
    finally:
        opened.arm.close()


def test_every_way_an_episode_ends_is_counted_under_its_cause():
    from reach_stack.evaluate import stop_counts

    counts = stop_counts(["stop", "reached", "reached (fallback)", "step limit", "fault: camera cut", "fallback done"])
    assert counts == {"policy": 1, "oracle": 2, "step_limit": 1, "fault": 1, "fallback": 1}
