"""The IK supervisor in the one episode loop: `rollout` applies its commands; episodes end by the env's protocol
(the policy's stop, the fallback's own "done", the oracle only with `terminate_on_success`)."""

from __future__ import annotations

import numpy as np
import pytest

from policies.command import Command, CommandKind, PolicyCommander, as_commander
from policies.errors import ConfigError
from policies.fallback import IKFallback
from policies.policy import FunctionPolicy
from policies.supervisor import Supervisor
from reach_stack.deploy import CameraCut
from reach_stack.env import ReachEnv
from reach_stack.rollout import STOP, rollout
from robots.catalogue import get_robot

SEED = 4


def _env(action_set: str = "paper", oracle: bool = False) -> ReachEnv:
    return ReachEnv(robot="puma560", action_set=action_set, terminate_on_success=oracle)


def _oracle_q(env: ReachEnv):
    """A stand-in for a trained policy: Q = minus the distance each move action would leave (privileged)."""
    fallback = IKFallback(env.arm.description)
    n_moves = env.action_set.deltas_rad.shape[0] - (1 if env.action_set.has_stop else 0)

    def q_values(_obs) -> np.ndarray:
        target = env.world.target_estimate()
        q = [-fallback.distance_m(env.arm.goal_rad + env.action_delta(a), target) for a in range(n_moves)]
        return np.array(q + ([-1.0] if env.action_set.has_stop else []))

    return q_values


def _supervisor(env: ReachEnv, q_values) -> Supervisor:
    return Supervisor(q_values, IKFallback(env.arm.description))


def test_the_policys_stop_ends_the_supervised_episode():
    env = _env("paper+stop")
    try:
        stop = env.action_set.stop_index
        sup = _supervisor(env, lambda _o: np.eye(env.action_set.n_actions)[stop])
        _, info = env.reset(seed=SEED)
        episode = rollout(env, sup, SEED, target_m=np.asarray(info["ee_position_m"]))
        assert episode.ended_by == STOP and episode.steps == 1 and episode.success
        assert sup.events == []
    finally:
        env.close()


@pytest.mark.parametrize(("oracle", "ended_by"), [(False, "fallback done"), (True, "reached (fallback)")])
def test_non_finite_q_hands_over_and_the_fallback_ends_the_episode(oracle, ended_by):
    env = _env("paper+stop", oracle=oracle)
    try:
        sup = _supervisor(env, lambda _o: np.full(env.action_set.n_actions, np.nan))
        episode = rollout(env, sup, SEED)
        assert episode.ended_by == ended_by and episode.success and not episode.faulted
        assert episode.final_distance_m < env.config.success_threshold_m
        assert [(e.tick, e.target.value) for e in sup.events] == [(1, "fallback")]
        assert "non-finite Q-values" in sup.events[0].reason
        assert len(episode.distances_m) == episode.steps + 1
    finally:
        env.close()


def test_a_camera_cut_mid_episode_hands_over_within_the_tick_and_the_fallback_reaches():
    env = _env()
    try:
        env.arm.camera = CameraCut(env.arm.camera, after_reads=3)  # the reset reads 1, each step 1 more
        sup = _supervisor(env, _oracle_q(env))
        episode = rollout(env, sup, SEED)
        assert not episode.faulted and episode.ended_by == "fallback done" and episode.success
        assert len(sup.events) == 1 and sup.events[0].tick == 4 and "camera frame missing" in sup.events[0].reason
    finally:
        env.close()


def test_without_the_supervisor_a_camera_cut_ends_the_episode_as_a_fault_and_stops_the_arm():
    env = _env()
    try:
        env.arm.camera = CameraCut(env.arm.camera, after_reads=3)
        episode = rollout(env, FunctionPolicy(lambda _o: 0), SEED)
        assert episode.faulted and "camera cut" in episode.ended_by
        assert env.arm.status.value == "fault"
    finally:
        env.close()


def test_an_arm_stopped_mid_episode_makes_the_supervisor_hold_and_the_episode_a_fault():
    env = _env()
    try:
        sup = _supervisor(env, _oracle_q(env))
        goals = []

        def stop_after_two(steps: int, _info) -> None:
            if steps == 2:
                env.arm.stop("e-stop pressed")
                goals.append(env.arm.goal_rad)

        episode = rollout(env, sup, SEED, status=stop_after_two)
        assert episode.faulted and "holding" in episode.ended_by and "e-stop pressed" in episode.ended_by
        assert episode.steps == 2 and np.array_equal(env.arm.goal_rad, goals[0])  # nothing sent after the stop
        assert sup.events == []
    finally:
        env.close()


def test_a_policy_rolls_out_as_the_gym_loop_over_step_does():
    """`rollout` through `ReachEnv.apply` gives the episode a plain loop over `ReachEnv.step` gives."""
    env = _env("paper+stop")
    try:
        actions = [0, 2, 4, 1, 3, 0, 0, 2, env.action_set.stop_index]
        obs, info = env.reset(seed=SEED)
        by_hand = [info["distance_m"]]
        rewards = 0.0
        for action in actions:
            obs, reward, terminated, truncated, info = env.step(action)
            by_hand.append(info["distance_m"])
            rewards += reward
            if terminated or truncated:
                break
        moves = iter(actions)
        episode = rollout(env, FunctionPolicy(lambda _o: next(moves)), SEED)
        assert episode.distances_m == by_hand and episode.total_reward == pytest.approx(rewards)
        assert episode.ended_by == STOP and episode.success == info["success"]
    finally:
        env.close()


def test_commands_are_typed_and_a_policy_becomes_a_commander():
    assert Command.act(3).kind is CommandKind.ACTION and Command.hold("why").holds
    assert Command.joint_delta(np.zeros(6), done=True).done
    with pytest.raises(ConfigError):
        Command(CommandKind.HOLD, action=1)
    policy = FunctionPolicy(lambda _o: 1)
    commander = as_commander(policy)
    assert isinstance(commander, PolicyCommander) and commander.command(None, None, None) == Command.act(1)
    sup = Supervisor(lambda _o: np.zeros(6), IKFallback(get_robot("puma560")))
    assert as_commander(sup) is sup


def test_the_fallbacks_command_is_what_its_step_applies_and_it_ends_on_the_goal():
    """`IKFallback.command` (decide, send nothing) and `IKFallback.step` (decide and apply) move twin arms alike."""
    envs = [_env(), _env()]
    try:
        for env in envs:
            env.reset(seed=SEED)
        target = envs[0].world.target_estimate()
        deciding, stepping = IKFallback(envs[0].arm.description), IKFallback(envs[1].arm.description)
        for _ in range(40):
            goal = envs[0].arm.goal_rad
            decided = deciding.command(envs[0].arm, target)
            assert np.array_equal(envs[0].arm.goal_rad, goal)  # nothing sent
            envs[0].apply(Command.joint_delta(decided.delta_rad))
            step = stepping.step(envs[1].arm, target)
            assert np.allclose(envs[0].arm.goal_rad, envs[1].arm.goal_rad) and decided.done == step.done
            if decided.done:
                break
        assert decided.done and step.success
    finally:
        for env in envs:
            env.close()
