"""The revisit guard: greedy in new states, the best untried action in a state it has left before."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.errors import ConfigError, NonFiniteError
from policies.revisit import RevisitGuard, frame_key, joint_key

# a 1-D corridor: state x in 0..10, the target at 10; action 0 = step left, 1 = step right, 2 = stay.
# This "policy" prefers left at x = 5 and right at x = 4: greedy loops 4 <-> 5 for ever.
LOOPING_Q = {4: [0.0, 1.0, -1.0], 5: [1.0, 0.5, -1.0]}
MOVES = (-1, +1, 0)


def corridor_q(obs: dict) -> np.ndarray:
    x = int(round(obs["joints"][0]))
    return np.asarray(LOOPING_Q.get(x, [0.0, 1.0, -1.0]))


def walk(policy, start: int = 3, steps: int = 30) -> list[int]:
    xs = [start]
    for _ in range(steps):
        xs.append(int(np.clip(xs[-1] + MOVES[policy({"joints": np.array([float(xs[-1])])})], 0, 10)))
        if xs[-1] == 10:
            break
    return xs


def test_greedy_loops_where_the_guard_gets_through():
    greedy = walk(lambda obs: int(corridor_q(obs).argmax()))
    assert greedy[-1] != 10 and greedy[-4:] == [4, 5, 4, 5]
    guard = RevisitGuard(corridor_q, joint_key(np.array([0.5])))
    path = walk(guard)
    # back at 4 it tries left, then stay, each state's untried actions best first, until right at 5
    assert path == [3, 4, 5, 4, 3, 2, 3, 3, 4, 4, 5, 6, 7, 8, 9, 10]
    assert guard.revised == 5


def test_a_policy_that_never_revisits_a_state_is_unchanged():
    guard = RevisitGuard(lambda obs: np.array([0.0, 1.0, -1.0]), joint_key(np.array([0.5])))
    assert walk(guard) == list(range(3, 11))
    assert guard.revised == 0


def test_reset_forgets_the_previous_episode():
    guard = RevisitGuard(corridor_q, joint_key(np.array([0.5])))
    walk(guard)
    guard.reset()
    assert guard.revised == 0 and guard.revised_total == 5
    first = guard({"joints": np.array([5.0])})
    assert first == 0, "a new episode starts greedy in every state"


def test_with_every_action_tried_it_falls_back_to_greedy():
    guard = RevisitGuard(lambda obs: np.array([0.2, 0.9, 0.1]), joint_key(np.array([1.0])))
    obs = {"joints": np.array([0.0])}
    assert [guard(obs) for _ in range(5)] == [1, 0, 2, 1, 1]


def test_nan_q_values_raise_like_the_greedy_policy():
    guard = RevisitGuard(lambda obs: np.array([0.0, np.nan]), frame_key)
    with pytest.raises(NonFiniteError, match="NaN"):
        guard(np.zeros((4, 84, 84), np.uint8))


def test_memory_is_bounded_oldest_state_first():
    guard = RevisitGuard(lambda obs: np.array([1.0, 0.0]), joint_key(np.array([1.0])), memory=2)
    for x in (0.0, 1.0, 2.0):
        assert guard({"joints": np.array([x])}) == 0
    assert guard({"joints": np.array([0.0])}) == 0, "state 0 was forgotten: greedy again"
    assert guard({"joints": np.array([2.0])}) == 1, "state 2 is remembered: its greedy action was tried"


@settings(max_examples=200, deadline=None)
@given(base=st.floats(-0.95, 0.95), noise=st.floats(-0.2, 0.2), step=st.sampled_from([1, 2, 5]))
def test_joint_keys_never_merge_poses_one_step_apart(base, noise, step):
    # resolution = half the smallest step, as revisit_guarded builds it; noise up to a fifth of a step
    smallest = 0.01
    key = joint_key(np.array([smallest / 2]))
    a = key({"joints": np.array([base])})
    b = key({"joints": np.array([base + step * smallest + noise * smallest])})
    assert a != b


def test_frame_key_depends_on_the_newest_frame_only():
    stack = np.zeros((4, 84, 84), np.uint8)
    older_changed, newest_changed = stack.copy(), stack.copy()
    older_changed[0, 0, 0] = 9
    newest_changed[-1, 0, 0] = 9
    assert frame_key(stack) == frame_key(older_changed) != frame_key(newest_changed)
    assert frame_key({"pixels": stack, "joints": np.zeros(3)}) == frame_key(stack)


@pytest.mark.parametrize("resolution", [[0.0], [-1.0], [np.nan], []])
def test_bad_settings_are_refused(resolution):
    with pytest.raises(ConfigError, match="resolution"):
        joint_key(np.array(resolution))
    with pytest.raises(ConfigError, match="memory"):
        RevisitGuard(lambda obs: np.zeros(2), frame_key, memory=0)
