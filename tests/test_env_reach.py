"""ReachEnv behaviour: gymnasium API, determinism, rewards, episode ends, actions, targets."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import reach_stack
from reach_stack.env import ReachEnv
from reach_stack.errors import ReachError, UnknownNameError
from reach_stack.rewards import LOG_FLOOR_M, get_reward
from reach_stack.targets import LATTICE_STEP_DEG, TargetConfig
from robots.dh import dh_ee_position
from robots.kinematics import Kinematics
from robots.workspace import ee_positions

ROBOTS = ("puma560", "rv6sl")


def make(robot: str = "puma560", **kwargs) -> ReachEnv:
    env = gymnasium.make(reach_stack.ENV_ID, robot=robot, **kwargs)
    return env.unwrapped


@pytest.fixture
def env():
    e = make()
    yield e
    e.close()


def action_for(env: ReachEnv, joint: int, step_deg: float) -> int:
    """Index of the action that moves policy joint `joint` by `step_deg` (sign included)."""
    want = np.zeros(env.action_set.deltas_rad.shape[1])
    want[joint] = np.deg2rad(step_deg)
    hits = [i for i, row in enumerate(env.action_set.deltas_rad) if np.allclose(row, want, atol=1e-12)]
    assert len(hits) == 1, f"no unique action for joint {joint} step {step_deg} deg"
    return hits[0]


def policy_q(env: ReachEnv) -> np.ndarray:
    return env.arm.read_state().positions_rad[list(env.description.policy_joints)]


def rollout(env: ReachEnv, seed: int, actions: list[int]):
    obs, info = env.reset(seed=seed)
    out = [(obs.copy(), 0.0, info)]
    for a in actions:
        obs, reward, term, trunc, info = env.step(a)
        out.append((obs.copy(), reward, info))
        if term or trunc:
            break
    return out


# ---------------------------------------------------------------------- gymnasium API
@pytest.mark.parametrize("robot", ROBOTS)
def test_check_env_passes_and_observation_is_4x84x84_uint8(robot):
    env = make(robot)
    try:
        check_env(env, skip_render_check=True)
        obs, info = env.reset(seed=0)
        assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
        assert env.observation_space.contains(obs)
        assert env.action_space.n == 6
        assert obs.std() > 0  # a picture, not a blank
    finally:
        env.close()


def test_info_carries_distance_ee_target_and_success(env):
    _, info = env.reset(seed=3)
    for key in ("distance_m", "ee_position_m", "target_m", "success"):
        assert key in info
    np.testing.assert_allclose(info["ee_position_m"], env.world.true_ee_position(), atol=1e-12)
    assert info["distance_m"] == pytest.approx(np.linalg.norm(info["ee_position_m"] - info["target_m"]))
    _, _, _, _, info = env.step(0)
    q = env.arm.read_state().positions_rad
    np.testing.assert_allclose(info["ee_position_m"], dh_ee_position(env.description, q), atol=1e-6)
    assert info["distance_m"] == pytest.approx(np.linalg.norm(info["ee_position_m"] - info["target_m"]))
    assert info["success"] == (info["distance_m"] < env.config.success_threshold_m)


# ---------------------------------------------------------------------- determinism
def test_same_seed_same_run_and_a_different_seed_differs():
    actions = [0, 2, 5, 1, 3, 4, 0, 0, 2, 5]
    envs = [make(), make(), make()]
    try:
        a, b = rollout(envs[0], 11, actions), rollout(envs[1], 11, actions)
        c = rollout(envs[2], 12, actions)
    finally:
        for e in envs:
            e.close()
    assert len(a) == len(b)
    for (obs_a, r_a, info_a), (obs_b, r_b, info_b) in zip(a, b, strict=True):
        np.testing.assert_array_equal(obs_a, obs_b)
        assert r_a == r_b
        assert info_a.keys() == info_b.keys()
        for key in info_a:
            np.testing.assert_array_equal(info_a[key], info_b[key])
    assert not np.array_equal(a[0][2]["target_m"], c[0][2]["target_m"])
    assert not np.array_equal(a[0][0], c[0][0])  # the target is in the picture


# ---------------------------------------------------------------------- rewards
MIXED_ACTIONS = [0, 0, 1, 2, 3, 3, 4, 5, 5, 1, 0, 2]


def _rollout_rewards(expected, **env_kw) -> np.ndarray:
    """Rewards of MIXED_ACTIONS from seed 5, each checked against expected(d_prev [m], d [m])."""
    env = make(terminate_on_success=False, **env_kw)
    try:
        _, info = env.reset(seed=5)
        rewards = []
        for a in MIXED_ACTIONS:
            d_prev = info["distance_m"]
            _, reward, _, _, info = env.step(a)
            assert reward == pytest.approx(expected(d_prev, info["distance_m"]), abs=1e-12)
            rewards.append(reward)
    finally:
        env.close()
    return np.array(rewards)


@pytest.mark.parametrize("scale_m", [0.05, 0.005])
def test_distance_reward_is_the_clipped_distance_gain(scale_m):
    rewards = _rollout_rewards(lambda d_prev, d: np.clip((d_prev - d) / scale_m, -1.0, 1.0),
                               reward="distance", reward_scale_m=scale_m)
    assert np.any(rewards > 0) and np.any(rewards < 0)
    if scale_m < 0.01:  # 5 deg moves the hand by centimetres: clipped
        assert np.any(np.abs(rewards) == 1.0)
    else:  # graded, not a sign
        assert np.any((np.abs(rewards) < 0.99) & (np.abs(rewards) > 0.01))


def test_log_distance_reward_is_the_log_ratio_of_the_distances_in_the_env():
    rewards = _rollout_rewards(
        lambda d_prev, d: np.clip(np.log((d_prev + LOG_FLOOR_M) / (d + LOG_FLOOR_M)), -1.0, 1.0),
        reward="log-distance")
    assert rewards.min() < 0 < rewards.max()


def test_log_distance_reward_pays_halving_the_distance_nearly_alike_far_and_near():
    log_reward, linear = get_reward("log-distance"), get_reward("distance")
    far, near = log_reward(0.40, 0.20, 0.05), log_reward(0.02, 0.01, 0.05)  # 40 -> 20 cm against 2 -> 1 cm
    assert far == pytest.approx(np.log(0.402 / 0.202)) and near == pytest.approx(np.log(0.022 / 0.012))
    assert near > 0.85 * far
    assert linear(0.02, 0.01, 0.05) < 0.25 * linear(0.40, 0.20, 0.05)  # the linear reward pays a fifth near it
    assert log_reward(0.0, 0.5, 0.05) == -1.0 and log_reward(0.5, 0.0, 0.05) == 1.0  # clipped, finite at 0
    assert log_reward(0.1, 0.1, 0.05) == 0.0


def test_paper_reward_is_the_sign_of_the_distance_change():
    env = make(reward="paper", terminate_on_success=False)
    try:
        _, info = env.reset(seed=5)
        seen = set()
        for a in MIXED_ACTIONS:
            d_prev = info["distance_m"]
            _, reward, _, _, info = env.step(a)
            assert reward == np.sign(d_prev - info["distance_m"])
            seen.add(reward)
    finally:
        env.close()
    assert seen == {1.0, -1.0}


# ---------------------------------------------------------------------- episode ends
def test_episode_truncates_after_75_steps(env):
    env.reset(seed=0, options={"target_m": (5.0, 5.0, 5.0)})  # far away: never a success
    for step in range(1, 76):
        _, _, term, trunc, info = env.step(step % 2)  # back and forth on J1
        assert not term
        assert trunc == (step == 75), f"truncated={trunc} at step {step}"
    assert info["steps"] == 75


def fixed_target_actions(env: ReachEnv) -> list[int]:
    """The action sequence that walks from home to the fixed target (offsets on the 5 deg lattice)."""
    actions = []
    for joint, offset in enumerate(env.config.target.fixed_offset_deg):
        n = round(offset / LATTICE_STEP_DEG)
        assert n * LATTICE_STEP_DEG == offset
        actions += [action_for(env, joint, np.sign(n) * LATTICE_STEP_DEG)] * abs(n)
    return actions


@pytest.mark.parametrize("robot", ROBOTS)
def test_reaching_the_fixed_target_terminates_with_success(robot):
    env = make(robot, targets="fixed")
    try:
        _, info = env.reset(seed=0)
        assert not info["success"]
        actions = fixed_target_actions(env)
        ends = []
        for a in actions:
            _, reward, term, trunc, info = env.step(a)
            assert term == info["success"] and not trunc
            ends.append(term)
        assert ends == [False] * (len(actions) - 1) + [True], "success only on the last action of the path"
        assert info["success"]
        assert info["distance_m"] < 1e-6
        assert reward > 0
    finally:
        env.close()


def test_success_bonus_is_added_on_the_successful_step():
    env = make(targets="fixed", success_bonus=10.0)
    try:
        _, info = env.reset(seed=0)
        for a in fixed_target_actions(env):
            d_prev = info["distance_m"]
            _, reward, term, _, info = env.step(a)
        assert term
        base = np.clip((d_prev - info["distance_m"]) / env.config.reward_scale_m, -1, 1)
        assert reward == pytest.approx(base + 10.0)
    finally:
        env.close()


def test_without_terminate_on_success_the_episode_goes_on():
    env = make(targets="fixed", terminate_on_success=False)
    try:
        env.reset(seed=0)
        for a in fixed_target_actions(env):
            _, _, term, trunc, info = env.step(a)
            assert not term and not trunc
        assert info["success"]
        _, _, term, trunc, info = env.step(0)  # step away
        assert not term and not trunc and not info["success"]
        steps = info["steps"]
        while not trunc:
            _, _, term, trunc, info = env.step(steps % 2)
            steps += 1
            assert not term
        assert info["steps"] == env.config.max_steps
    finally:
        env.close()


# ---------------------------------------------------------------------- actions
def test_noop_action_leaves_the_pose_unchanged():
    env = make(action_set="paper+noop", reward="paper")
    try:
        assert env.action_space.n == 7
        env.reset(seed=2)
        env.step(0)
        q, ee = policy_q(env), env.world.true_ee_position()
        noop = action_for(env, 0, 0.0)
        _, reward, _, _, info = env.step(noop)
        np.testing.assert_array_equal(policy_q(env), q)
        np.testing.assert_allclose(info["ee_position_m"], ee, atol=1e-12)
        np.testing.assert_array_equal(info["applied_delta_rad"], 0.0)
        assert reward == 0.0
    finally:
        env.close()


def test_fine_action_set_has_twelve_actions_with_one_degree_steps():
    env = make(action_set="fine")
    try:
        assert env.action_space.n == 12
        env.reset(seed=0)
        before = policy_q(env)
        _, _, _, _, info = env.step(action_for(env, 1, -1.0))
        np.testing.assert_allclose(policy_q(env) - before, np.deg2rad([0.0, -1.0, 0.0]), atol=1e-9)
        np.testing.assert_allclose(info["applied_delta_rad"], np.deg2rad([0.0, -1.0, 0.0]), atol=1e-12)
    finally:
        env.close()


@pytest.mark.parametrize("robot", ROBOTS)
def test_an_action_against_a_joint_limit_is_clamped(robot):
    env = make(robot, terminate_on_success=False, max_steps=200)
    try:
        env.reset(seed=0, options={"target_m": (5.0, 5.0, 5.0)})
        joint = 1
        a = action_for(env, joint, -LATTICE_STEP_DEG)
        asked = np.deg2rad(LATTICE_STEP_DEG)
        lower = env.description.lower[env.description.policy_joints[joint]]
        for _ in range(199):
            before = policy_q(env)[joint]
            _, _, _, _, info = env.step(a)
            applied = info["applied_delta_rad"][joint]
            if abs(applied) < asked - 1e-9:
                break
            assert applied == pytest.approx(-asked, abs=1e-12)
        else:
            pytest.fail("the joint never reached its lower limit")
        assert policy_q(env)[joint] == pytest.approx(lower, abs=1e-9)
        assert applied == pytest.approx(lower - before, abs=1e-9)
        _, _, _, _, info = env.step(a)  # at the limit: nothing left to apply
        assert info["applied_delta_rad"][joint] == pytest.approx(0.0, abs=1e-12)
        assert policy_q(env)[joint] == pytest.approx(lower, abs=1e-9)
    finally:
        env.close()


def test_an_action_outside_the_space_is_refused(env):
    env.reset(seed=0)
    with pytest.raises(ReachError, match="0..5"):
        env.step(6)


# ---------------------------------------------------------------------- bad names
@pytest.mark.parametrize(
    ("key", "valid"),
    [
        ("action_set", ["fine", "fine+noop", "paper", "paper+noop"]),
        ("reward", ["distance", "paper"]),
        ("targets", ["fixed", "lattice", "random"]),
    ],
)
def test_an_unknown_name_lists_the_valid_ones(key, valid):
    with pytest.raises(UnknownNameError) as err:
        make(**{key: "bogus"})
    message = str(err.value)
    assert "bogus" in message
    for name in valid:
        assert name in message


# ---------------------------------------------------------------------- targets
def test_reset_option_places_the_target(env):
    target = np.array([0.3, -0.2, 0.5])
    _, info = env.reset(seed=0, options={"target_m": target.tolist()})
    np.testing.assert_array_equal(info["target_m"], target)
    np.testing.assert_array_equal(env.world.target_estimate(), target)
    assert info["distance_m"] == pytest.approx(np.linalg.norm(env.world.true_ee_position() - target))


@pytest.mark.parametrize("bad", [(0.1, 0.2), (0.1, np.nan, 0.3), (np.inf, 0, 0), "here"])
def test_a_bad_target_option_is_refused(env, bad):
    with pytest.raises(ReachError, match="target"):
        env.reset(seed=0, options={"target_m": bad})


def test_random_targets_are_reachable_within_the_limits_and_vary_with_the_seed():
    env = make(targets="random")
    try:
        targets = np.array([env.reset(seed=s)[1]["target_m"] for s in range(5)])
        desc = env.description
    finally:
        env.close()
    assert len({tuple(t) for t in targets}) == 5
    kin = Kinematics(desc)
    for t in targets:
        res = kin.ik(t, joints=desc.policy_joints, tol_m=1e-5)
        assert res.success, f"target {t} is not an FK image of a within-limits pose"
        assert np.all(res.q >= desc.lower) and np.all(res.q <= desc.upper)


def test_lattice_targets_sit_on_the_five_degree_lattice_around_home():
    env = make(targets="lattice")
    try:
        targets = np.array([env.reset(seed=s)[1]["target_m"] for s in range(6)])
        desc = env.description
    finally:
        env.close()
    assert len({tuple(t) for t in targets}) > 1
    span = np.floor(np.asarray(TargetConfig().span_deg) / LATTICE_STEP_DEG).astype(int)
    axes = [np.arange(-s, s + 1) * LATTICE_STEP_DEG for s in span]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    q = np.tile(desc.home, (len(grid), 1))
    q[:, list(desc.policy_joints)] += np.deg2rad(grid)
    q = q[np.all((q >= desc.lower) & (q <= desc.upper), axis=1)]
    lattice = ee_positions(desc, q)
    for t in targets:
        assert np.min(np.linalg.norm(lattice - t, axis=1)) < 1e-9
