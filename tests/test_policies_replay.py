"""The frame-once replay buffer against a brute-force model of what was inserted."""

from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.errors import ConfigError, ReplayError
from policies.observation import FrameStack, Observation
from policies.replay import ReplayBuffer


def frame_for(i: int) -> np.ndarray:
    """A frame that encodes its id in its first two pixels."""
    frame = np.full((84, 84), (i * 7) % 256, np.uint8)
    frame[0, 0], frame[0, 1] = i % 256, i // 256
    return frame


def frame_id(frame: np.ndarray) -> int:
    return int(frame[0, 0]) + 256 * int(frame[0, 1])


def add(buffer: ReplayBuffer, obs: np.ndarray, action: int, reward: float, nxt: np.ndarray, *flags, **kwargs) -> None:
    """`buffer.add` of the pixel stacks `obs` and `nxt` as observations."""
    buffer.add(Observation(obs), action, reward, Observation(nxt), *flags, **kwargs)


@dataclass
class Episode:
    obs: list[np.ndarray] = field(default_factory=list)  # FrameStack output, len = steps + 1
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    first_frame: int = 0  # global frame index of the reset frame
    ended: bool = False
    terminated: bool = False


def fill(buffer: ReplayBuffer, lengths: list[int], terminated: list[bool], last_unfinished: bool,
         env_index: int = 0, id_offset: int = 0, frames_before: int = 0) -> list[Episode]:
    """Insert episodes through FrameStack; returns what was inserted."""
    episodes, stack, fid, g = [], FrameStack(), id_offset, frames_before
    for e, length in enumerate(lengths):
        ep = Episode(first_frame=g)
        ep.obs.append(stack.reset(frame_for(fid)))
        fid, g = fid + 1, g + 1
        for t in range(length):
            ep.obs.append(stack.push(frame_for(fid)))
            fid, g = fid + 1, g + 1
            last = t == length - 1 and not (last_unfinished and e == len(lengths) - 1)
            term, trunc = last and terminated[e], last and not terminated[e]
            ep.actions.append(fid % 5)
            ep.rewards.append(float(fid % 7 - 3))
            add(buffer, ep.obs[t], ep.actions[t], ep.rewards[t], ep.obs[t + 1], term, trunc, env_index)
        ep.ended, ep.terminated = not (last_unfinished and e == len(lengths) - 1), terminated[e]
        episodes.append(ep)
    return episodes


def expected_transitions(episodes: list[Episode], n: int, gamma: float, slots: int, total_frames: int,
                         frames: int = 4) -> dict[int, tuple]:
    """Brute force: obs-frame id -> (obs, action, return, next_obs, discount) of sampleable ones."""
    oldest_kept = total_frames - slots
    out = {}
    for ep in episodes:
        steps = len(ep.actions)
        for t in range(steps):
            if ep.ended:
                m = min(n, steps - t)
            elif t + n <= steps:
                m = n
            else:
                continue
            g0 = ep.first_frame + t
            if g0 - min(frames - 1, t) < oldest_kept:
                continue
            ret = sum(gamma**k * ep.rewards[t + k] for k in range(m))
            terminal = ep.ended and ep.terminated and t + m == steps
            out[frame_id(ep.obs[t][-1])] = (ep.obs[t], ep.actions[t], ret, ep.obs[t + m],
                                            0.0 if terminal else gamma**m)
    return out


def check_batch(buffer: ReplayBuffer, expected: dict[int, tuple], batch_size: int) -> None:
    batch = buffer.sample(batch_size)
    for i in range(batch_size):
        obs = batch.obs[i].numpy()
        key = frame_id(obs[-1])
        assert key in expected, f"sampled a transition that is not sampleable (frame {key})"
        e_obs, e_action, e_return, e_next, e_discount = expected[key]
        np.testing.assert_array_equal(obs, e_obs)
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), e_next)
        assert int(batch.actions[i]) == e_action
        assert float(batch.returns[i]) == pytest.approx(e_return, rel=1e-5, abs=1e-5)
        assert float(batch.discounts[i]) == pytest.approx(e_discount, rel=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 12), min_size=1, max_size=8),
    ends=st.lists(st.booleans(), min_size=8, max_size=8),
    last_unfinished=st.booleans(),
    n_step=st.integers(1, 4),
    gamma=st.sampled_from([0.5, 0.95, 1.0]),
    slots=st.integers(9, 90),
    seed=st.integers(0, 2**16),
)
def test_sampled_transitions_equal_what_framestack_produced(lengths, ends, last_unfinished, n_step, gamma,
                                                            slots, seed) -> None:
    buffer = ReplayBuffer(slots, n_step=n_step, gamma=gamma, rng=seed)
    episodes = fill(buffer, lengths, ends, last_unfinished)
    total = sum(lengths) + len(lengths)
    expected = expected_transitions(episodes, n_step, gamma, slots, total)
    assert buffer.valid_positions().shape[1] == len(expected)
    if expected:
        check_batch(buffer, expected, 64)
    else:
        with pytest.raises(ReplayError, match="no sampleable transition"):
            buffer.sample(4)


def test_n_step_return_bootstraps_on_truncation_not_on_termination() -> None:
    for terminated, last_discount in ((True, 0.0), (False, 0.5)):
        buffer = ReplayBuffer(50, n_step=2, gamma=0.5, rng=0)
        stack = FrameStack()
        obs = [stack.reset(frame_for(0))] + [stack.push(frame_for(i)) for i in range(1, 5)]
        for t, r in enumerate([1.0, 2.0, 3.0, 4.0]):
            last = t == 3
            add(buffer, obs[t], 0, r, obs[t + 1], last and terminated, last and not terminated)
        got = {frame_id(b.obs[-1].numpy()): (float(b.returns), float(b.discounts))
               for b in _all(buffer)}
        assert got[0] == (1.0 + 0.5 * 2.0, 0.25)
        assert got[2] == (3.0 + 0.5 * 4.0, 0.25 if not terminated else 0.0)
        assert got[3] == (4.0, last_discount)


class _Row:
    def __init__(self, batch, i):
        self.obs, self.returns, self.discounts = batch.obs[i], batch.returns[i], batch.discounts[i]


def _all(buffer: ReplayBuffer) -> list[_Row]:
    batch = buffer.sample(400)
    return [_Row(batch, i) for i in range(400)]


def test_circular_store_wraps_and_drops_stacks_that_reach_overwritten_frames() -> None:
    slots = 20
    buffer = ReplayBuffer(slots, n_step=1, gamma=0.9, rng=3)
    episodes = fill(buffer, [9, 9, 9], [False, True, False], last_unfinished=False)
    total = 30
    expected = expected_transitions(episodes, 1, 0.9, slots, total)
    # frames 0..9 are overwritten: episode 0 is gone; episode 1 starts at frame 10 and is whole
    assert sorted(expected) == [*range(10, 19), *range(20, 29)]
    assert buffer.valid_positions().shape[1] == len(expected)
    assert len(buffer) == 18
    check_batch(buffer, expected, 200)
    # a 1-step episode writes 2 frames over frames 10, 11: transitions whose stack reaches them go
    more = fill(buffer, [1], [True], last_unfinished=False, id_offset=100, frames_before=total)
    expected = expected_transitions(episodes + more, 1, 0.9, slots, total + 2)
    assert sorted(expected) == [*range(15, 19), *range(20, 29), 100]
    assert buffer.valid_positions().shape[1] == len(expected)
    check_batch(buffer, expected, 200)


def test_streams_of_vectorised_envs_never_mix() -> None:
    buffer = ReplayBuffer(200, n_step=2, gamma=0.9, num_envs=2, rng=1)
    stacks = [FrameStack(), FrameStack()]
    inserted: dict[int, list] = {}
    obs = [stacks[e].reset(frame_for(1000 * e)) for e in range(2)]
    for t in range(1, 13):  # both envs step in lockstep, episodes of 6 steps
        for e in range(2):
            done = t % 6 == 0
            nxt = stacks[e].push(frame_for(1000 * e + t))
            add(buffer, obs[e], e, float(e), nxt, done, False, env_index=e)
            inserted[frame_id(obs[e][-1])] = obs[e]
            obs[e] = stacks[e].reset(frame_for(1000 * e + 100 + t)) if done else nxt
    batch = buffer.sample(300)
    for i in range(300):
        key = frame_id(batch.obs[i][-1].numpy())
        np.testing.assert_array_equal(batch.obs[i].numpy(), inserted[key])
        assert int(batch.actions[i]) == (key >= 1000)
        ids = [frame_id(f) for f in batch.next_obs[i].numpy()]
        assert all((x >= 1000) == (key >= 1000) for x in ids)


def test_same_seed_same_samples_and_state_round_trip() -> None:
    a, b = ReplayBuffer(100, n_step=3, rng=7), ReplayBuffer(100, n_step=3, rng=7)
    for buf in (a, b):
        fill(buf, [10, 30, 40], [True, False, True], last_unfinished=True)
    c = ReplayBuffer.from_state_dict(a.state_dict())
    first, second, third = a.sample(16), b.sample(16), c.sample(16)
    for x, y in ((first, second), (first, third)):
        for name in ("obs", "actions", "returns", "next_obs", "discounts"):
            assert getattr(x, name).equal(getattr(y, name))


def test_memory_per_transition_is_about_one_frame() -> None:
    report = ReplayBuffer(1000).memory_report(episode_steps=75)
    assert report["bytes_per_transition"] < 84 * 84 * 1.02 + 32
    assert report["naive_bytes_per_transition"] >= 2 * 4 * 84 * 84
    assert report["ratio"] > 7.5


def test_inconsistent_input_is_refused() -> None:
    buffer = ReplayBuffer(100)
    stack = FrameStack()
    o0 = stack.reset(frame_for(0))
    o1 = stack.push(frame_for(1))
    with pytest.raises(ReplayError, match="first frame repeated"):
        add(buffer, o1, 0, 0.0, stack.push(frame_for(2)), False, False)
    add(buffer, o0, 0, 0.0, o1, False, False)
    with pytest.raises(ReplayError, match="does not continue"):
        add(buffer, o0, 0, 0.0, o1, False, False)
    buffer.end_episode()
    add(buffer, o0, 0, 0.0, o1, False, False)  # a new episode after end_episode is fine
    with pytest.raises(ReplayError, match="env_index"):
        add(buffer, o1, 0, 0.0, o1, False, False, env_index=1)
    with pytest.raises(ReplayError, match="action"):
        add(buffer, o1, -1, 0.0, o1, False, False)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ConfigError, match="capacity"):
        ReplayBuffer(5)
    with pytest.raises(ConfigError, match="n_step"):
        ReplayBuffer(100, n_step=0)
    with pytest.raises(ConfigError, match="gamma"):
        ReplayBuffer(100, gamma=0.0)
    with pytest.raises(ReplayError, match="no sampleable"):
        ReplayBuffer(100).sample(1)
