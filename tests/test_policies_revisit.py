"""The revisit guard: greedy in new states, the best untried action in a state it has left before."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.errors import ConfigError, NonFiniteError, ObservationError
from policies.observation import Observation
from policies.policy import EpsilonPolicy, QFunctionPolicy
from policies.revisit import JointKey, RevisitGuard, frame_key

# a 1-D corridor: state x in 0..10, the target at 10; action 0 = step left, 1 = step right, 2 = stay.
# This "policy" prefers left at x = 5 and right at x = 4: greedy loops 4 <-> 5 for ever.
LOOPING_Q = {4: [0.0, 1.0, -1.0], 5: [1.0, 0.5, -1.0]}
MOVES = (-1, +1, 0)


PIXELS = np.zeros((4, 84, 84), np.uint8)


def joints_obs(joints) -> Observation:
    """An observation of blank pixels and `joints`."""
    return Observation(PIXELS, np.asarray(joints))


def corridor_q(obs: Observation) -> np.ndarray:
    x = int(round(obs.joints[0]))
    return np.asarray(LOOPING_Q.get(x, [0.0, 1.0, -1.0]))


def walk(policy, start: int = 3, steps: int = 30) -> list[int]:
    xs = [start]
    for _ in range(steps):
        xs.append(int(np.clip(xs[-1] + MOVES[policy.act(joints_obs([float(xs[-1])]))], 0, 10)))
        if xs[-1] == 10:
            break
    return xs


def test_greedy_loops_where_the_guard_gets_through():
    greedy = walk(QFunctionPolicy(corridor_q))
    assert greedy[-1] != 10 and greedy[-4:] == [4, 5, 4, 5]
    guard = RevisitGuard(corridor_q, JointKey(np.array([1.0])))
    path = walk(guard)
    # back at 4 it tries left, then stay, each state's untried actions best first, until right at 5
    assert path == [3, 4, 5, 4, 3, 2, 3, 3, 4, 4, 5, 6, 7, 8, 9, 10]
    assert guard.revised == 5


def test_a_policy_that_never_revisits_a_state_is_unchanged():
    guard = RevisitGuard(lambda obs: np.array([0.0, 1.0, -1.0]), JointKey(np.array([1.0])))
    assert walk(guard) == list(range(3, 11))
    assert guard.revised == 0


def test_reset_forgets_the_previous_episode():
    guard = RevisitGuard(corridor_q, JointKey(np.array([1.0])))
    walk(guard)
    guard.reset()
    assert guard.revised == 0 and guard.revised_total == 5
    first = guard.act(joints_obs([5.0]))
    assert first == 0, "a new episode starts greedy in every state"


def test_with_every_action_tried_it_falls_back_to_greedy():
    guard = RevisitGuard(lambda obs: np.array([0.2, 0.9, 0.1]), JointKey(np.array([1.0])))
    obs = joints_obs([0.0])
    assert [guard.act(obs) for _ in range(5)] == [1, 0, 2, 1, 1]


def test_nan_q_values_raise_like_the_greedy_policy():
    guard = RevisitGuard(lambda obs: np.array([0.0, np.nan]), frame_key)
    with pytest.raises(NonFiniteError, match="NaN"):
        guard.act(Observation(PIXELS))


def test_memory_is_bounded_oldest_state_first():
    guard = RevisitGuard(lambda obs: np.array([1.0, 0.0]), JointKey(np.array([1.0])), memory=2)
    for x in (0.0, 1.0, 2.0):
        assert guard.act(joints_obs([x])) == 0
    assert guard.act(joints_obs([0.0])) == 0, "state 0 was forgotten: greedy again"
    assert guard.act(joints_obs([2.0])) == 1, "state 2 is remembered: its greedy action was tried"


@settings(max_examples=300, deadline=None)
@given(start=st.floats(-0.9, 0.9), steps=st.integers(-20, 20), noise=st.floats(-0.45, 0.45),
       step=st.sampled_from([0.005, 0.0116, 0.05]))
def test_joint_keys_count_steps_from_the_start_and_tolerate_noise_below_half_a_step(start, steps, noise, step):
    key = JointKey(np.array([step]))
    assert key(joints_obs([start])) == (0,)  # the episode's first pose is the origin
    assert key(joints_obs([start + (steps + noise) * step])) == (steps,)
    assert key(joints_obs([start + (steps + 1 + noise) * step])) == (steps + 1,)  # one step on


def test_a_new_episode_gets_a_new_origin():
    key = JointKey(np.array([0.1, 0.1]))
    assert key(joints_obs([0.3, -0.2])) == (0, 0)
    assert key(joints_obs([0.4, -0.2])) == (1, 0)
    key.reset()
    assert key(joints_obs([0.4, -0.2])) == (0, 0)


def test_an_action_replaced_by_exploration_is_recorded_as_the_one_taken():
    guard = RevisitGuard(lambda obs: np.array([0.2, 0.9, 0.1]), JointKey(np.array([1.0])))
    obs = joints_obs([0.0])
    assert guard.act(obs) == 1
    guard.taken_instead(2)  # epsilon took action 2 instead of the greedy 1
    assert guard.act(obs) == 1, "the greedy action was never taken from this state: it is still untried"
    assert guard.act(obs) == 0 and guard.revised == 1


def test_frame_key_depends_on_the_newest_frame_only():
    stack = np.zeros((4, 84, 84), np.uint8)
    older_changed, newest_changed = stack.copy(), stack.copy()
    older_changed[0, 0, 0] = 9
    newest_changed[-1, 0, 0] = 9
    assert frame_key(Observation(stack)) == frame_key(Observation(older_changed))
    assert frame_key(Observation(stack)) != frame_key(Observation(newest_changed))
    assert frame_key(Observation(stack, np.zeros(3, np.float32))) == frame_key(Observation(stack))


def test_the_joint_key_refuses_an_observation_without_joints():
    with pytest.raises(ObservationError, match="pixels only"):
        JointKey(np.array([1.0]))(Observation(PIXELS))


@pytest.mark.parametrize("step", [[0.0], [-1.0], [np.nan], []])
def test_bad_settings_are_refused(step):
    with pytest.raises(ConfigError, match="step"):
        JointKey(np.array(step))
    with pytest.raises(ConfigError, match="memory"):
        RevisitGuard(lambda obs: np.zeros(2), frame_key, memory=0)


def test_the_envs_guard_keys_count_the_smallest_action_steps_of_each_joint():
    from reach_stack.env import ReachConfig, ReachEnv
    from reach_stack.policy_files import revisit_guarded

    env = ReachEnv(robot="puma560", config=ReachConfig(joint_input=True, action_set="fine", targets="random"))
    try:
        guard = revisit_guarded(lambda obs: np.zeros(env.action_space.n), env)
        deltas = np.rad2deg(env.action_set.deltas_rad)
        plus_1deg_j1 = int(np.flatnonzero(np.isclose(deltas[:, 0], 1.0))[0])
        plus_5deg_j2 = int(np.flatnonzero(np.isclose(deltas[:, 1], 5.0))[0])
        obs = Observation.from_gym(env.reset(seed=3)[0])
        guard.reset()
        assert guard.key(obs) == (0, 0, 0)
        obs = Observation.from_gym(env.step(plus_1deg_j1)[0])
        assert guard.key(obs) == (1, 0, 0)
        obs = Observation.from_gym(env.step(plus_5deg_j2)[0])
        assert guard.key(obs) == (1, 5, 0)
        noisy = Observation(obs.pixels, obs.joints + 0.4 * guard.key.step)  # settling error below half a step
        assert guard.key(noisy) == (1, 5, 0)
    finally:
        env.close()


class _CountingPolicy:
    def __init__(self) -> None:
        self.resets = 0

    def act(self, obs) -> int:
        return 0

    def reset(self) -> None:
        self.resets += 1


def test_every_episode_loop_resets_a_policy_with_memory_through_epsilon_too():
    from reach_stack.deploy import run_episode
    from reach_stack.env import ReachEnv
    from reach_stack.evaluate import evaluate
    env = ReachEnv(robot="puma560")
    try:
        counting = _CountingPolicy()
        evaluate(EpsilonPolicy(counting, env.action_space.n, 0.5, seed=1), env, episodes=2, seed=0)
        assert counting.resets == 2
        run_episode(env, counting, seed=5)
        assert counting.resets == 3
    finally:
        env.close()
