"""DQNAgent: targets, cadence, target sync, exploration, non-finite guards, learning a toy task."""

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from policies.agent import DQNAgent, linear_epsilon
from policies.errors import NonFiniteError
from policies.observation import Observation, ObservationBatch
from policies.presets import AgentConfig
from policies.runtime import RuntimeConfig

RUNTIME = RuntimeConfig(threads=1, precision="fp32")
"""How the agents of these tests compute."""

torch.set_num_threads(1)

TINY = AgentConfig(replay_capacity=400, learning_starts=8, batch_size=8, train_freq=1, n_step=1,
                   target_update_interval=10, lr=1e-3)


def random_obs(rng: np.random.Generator) -> np.ndarray:
    return np.repeat(rng.integers(0, 256, size=(1, 84, 84), dtype=np.uint8), 4, axis=0)


def fill(agent: DQNAgent, steps: int, seed: int = 0, episode: int = 5) -> None:
    """Random transitions straight into the agent's replay (no updates)."""
    rng = np.random.default_rng(seed)
    obs = random_obs(rng)
    for t in range(steps):
        nxt = np.concatenate([obs[1:], rng.integers(0, 256, size=(1, 84, 84), dtype=np.uint8)])
        done = (t + 1) % episode == 0
        agent.replay.add(Observation(obs), int(rng.integers(agent.n_actions)), float(rng.uniform(-1, 1)),
                         Observation(nxt),
                         done and t % 2 == 0, done and t % 2 == 1)
        obs = random_obs(rng) if done else nxt


class SideEnv:
    """One-step toy task: a bright bar on the left (state 0) or right (state 1); reward +1 for
    the action equal to the state, -1 otherwise; each episode terminates after one step."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.state = 0

    def reset(self) -> np.ndarray:
        self.state = int(self.rng.integers(2))
        return self.render(self.state)

    @staticmethod
    def render(state: int) -> np.ndarray:
        obs = np.zeros((4, 84, 84), np.uint8)
        obs[:, 20:64, (8 if state == 0 else 56):(28 if state == 0 else 76)] = 255
        return obs

    def step(self, action: int) -> tuple[np.ndarray, float, bool]:
        return self.render(self.state), (1.0 if action == self.state else -1.0), True


def run(agent: DQNAgent, env: SideEnv, steps: int) -> list[int]:
    actions = []
    for _ in range(steps):
        obs = env.reset()
        action = agent.act(Observation(obs), agent.env_steps)
        nxt, reward, term = env.step(action)
        agent.observe(Observation(obs), action, reward, Observation(nxt), term, False)
        actions.append(action)
    return actions


def test_linear_epsilon_schedule() -> None:
    assert linear_epsilon(0, 1.0, 0.1, 100) == 1.0
    assert linear_epsilon(50, 1.0, 0.1, 100) == pytest.approx(0.55)
    assert linear_epsilon(100, 1.0, 0.1, 100) == linear_epsilon(10**6, 1.0, 0.1, 100) == 0.1
    assert linear_epsilon(0, 1.0, 0.1, 0) == 0.1


def test_agent_learns_toy_task_with_negative_q_values() -> None:
    config = dataclasses.replace(TINY, epsilon_start=1.0, epsilon_end=0.1, epsilon_decay_steps=100, gamma=0.9)
    agent = DQNAgent(config, 2, seed=0, runtime=RUNTIME)
    run(agent, SideEnv(1), 250)
    q = agent.q_values(ObservationBatch(np.stack([SideEnv.render(0), SideEnv.render(1)])))
    assert list(q.argmax(axis=1)) == [0, 1]
    assert q[0, 1] < -0.5 and q[1, 0] < -0.5, q  # a ReLU head could not output these
    assert q[0, 0] > 0.5 and q[1, 1] > 0.5, q


@pytest.mark.parametrize("double", [True, False])
def test_update_loss_is_huber_on_the_dqn_target(double: bool) -> None:
    agent = DQNAgent(dataclasses.replace(TINY, double_dqn=double, n_step=2, gamma=0.8, huber_delta=0.5), 4,
                     seed=2, runtime=RUNTIME)
    fill(agent, 60)
    with torch.no_grad():  # make target and online differ so Double DQN matters
        for p in agent.target.parameters():
            p.add_(0.05 * torch.randn_like(p))
    rng_state = agent.replay.rng.bit_generator.state
    batch = agent.replay.sample(TINY.batch_size)
    agent.replay.rng.bit_generator.state = rng_state
    with torch.no_grad():
        q_next_t, q_next_o = agent.target(batch.next_obs), agent.online(batch.next_obs)
        best = q_next_o.argmax(1) if double else q_next_t.argmax(1)
        y = batch.returns + batch.discounts * q_next_t[torch.arange(len(best)), best]
        q = agent.online(batch.obs)[torch.arange(len(best)), batch.actions]
        expected = F.smooth_l1_loss(q, y, beta=0.5).item()
    stats = agent.update()
    assert stats["loss"] == pytest.approx(expected, rel=1e-5)
    assert set(stats) == {"loss", "q_mean", "grad_norm"}


def _equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


def test_hard_target_sync_every_k_updates() -> None:
    agent = DQNAgent(dataclasses.replace(TINY, target_update_interval=3), 3, seed=0, runtime=RUNTIME)
    fill(agent, 40)
    assert _equal(agent.online, agent.target)
    agent.update()
    agent.update()
    assert not _equal(agent.online, agent.target)
    agent.update()
    assert _equal(agent.online, agent.target)


def test_polyak_target_update() -> None:
    agent = DQNAgent(dataclasses.replace(TINY, tau=0.25), 3, seed=0, runtime=RUNTIME)
    fill(agent, 40)
    before = {k: v.clone() for k, v in agent.target.state_dict().items()}
    agent.update()
    online = agent.online.state_dict()
    for k, v in agent.target.state_dict().items():
        torch.testing.assert_close(v, 0.75 * before[k] + 0.25 * online[k])


def test_step_cadence_train_freq_gradient_steps_learning_starts() -> None:
    config = dataclasses.replace(TINY, learning_starts=10, batch_size=4, train_freq=4, gradient_steps=2)
    agent = DQNAgent(config, 3, seed=0, runtime=RUNTIME)
    rng = np.random.default_rng(0)
    obs, update_steps = random_obs(rng), []
    for step in range(1, 31):
        nxt = np.concatenate([obs[1:], rng.integers(0, 256, (1, 84, 84), dtype=np.uint8)])
        stats = agent.observe(Observation(obs), 0, 0.0, Observation(nxt), False, False)
        if stats:
            update_steps.append((step, len(stats)))
        obs = nxt
    assert update_steps == [(13, 2), (17, 2), (21, 2), (25, 2), (29, 2)]  # 10 stored, then every 4th
    assert agent.updates == 10 and agent.env_steps == 30


def test_episode_cadence_defers_updates_to_episode_end() -> None:
    config = dataclasses.replace(TINY, learning_starts=8, batch_size=4, train_freq=4, update_mode="episode")
    agent = DQNAgent(config, 3, seed=0, runtime=RUNTIME)
    rng = np.random.default_rng(0)
    returned = []
    for _ in range(3):  # 3 episodes of 10 steps
        obs = random_obs(rng)
        for t in range(10):
            nxt = np.concatenate([obs[1:], rng.integers(0, 256, (1, 84, 84), dtype=np.uint8)])
            returned.append(len(agent.observe(Observation(obs), 0, 0.0, Observation(nxt), False, t == 9)))
            obs = nxt
    ends = returned[9::10]
    assert sum(returned) == sum(ends) == agent.updates  # nothing mid-episode
    assert ends == [0, 3, 2]  # accrual from the 8th stored transition: steps 8..30 -> 5 updates


def test_exploration_is_uniform_at_epsilon_one_and_greedy_is_argmax() -> None:
    agent = DQNAgent(dataclasses.replace(TINY, epsilon_start=1.0, epsilon_end=1.0), 6, seed=4, runtime=RUNTIME)
    obs = Observation(random_obs(np.random.default_rng(1)))
    counts = np.bincount([agent.act(obs, 0) for _ in range(1200)], minlength=6) / 1200
    assert counts.min() > 0.12 and counts.max() < 0.21
    best = int(agent.q_values(obs).argmax())
    assert all(agent.act(obs, 0, greedy=True) == best for _ in range(5))
    batch = ObservationBatch(np.stack([random_obs(np.random.default_rng(i)) for i in range(3)]))
    np.testing.assert_array_equal(agent.act_batch(batch, 0, greedy=True), agent.q_values(batch).argmax(1))


def test_same_seed_same_actions_and_init() -> None:
    a, b = DQNAgent(TINY, 6, seed=9, runtime=RUNTIME), DQNAgent(TINY, 6, seed=9, runtime=RUNTIME)
    assert _equal(a.online, b.online)
    obs = Observation(random_obs(np.random.default_rng(0)))
    assert [a.act(obs, 0) for _ in range(50)] == [b.act(obs, 0) for _ in range(50)]
    assert not _equal(a.online, DQNAgent(TINY, 6, seed=10, runtime=RUNTIME).online)


def test_nan_reward_raises_before_the_weights_change() -> None:
    agent = DQNAgent(dataclasses.replace(TINY, batch_size=64), 3, seed=0, runtime=RUNTIME)
    fill(agent, 40)
    agent.replay._slot["reward"][0, :40] = np.nan
    before = {k: v.clone() for k, v in agent.online.state_dict().items()}
    with pytest.raises(NonFiniteError, match="non-finite loss"):
        agent.update()
    assert agent.updates == 0
    assert all(torch.equal(v, before[k]) for k, v in agent.online.state_dict().items())


def test_nan_weights_raise_when_acting() -> None:
    agent = DQNAgent(TINY, 3, seed=0, runtime=RUNTIME)
    with torch.no_grad():
        agent.online.out.bias.fill_(float("nan"))
    with pytest.raises(NonFiniteError, match="checkpoint"):
        agent.act(Observation(random_obs(np.random.default_rng(0))), 10**6, greedy=True)


def test_runtime_sets_torch_threads() -> None:
    try:
        DQNAgent(TINY, 2, runtime=dataclasses.replace(RUNTIME, threads=2))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)


def test_bf16_autocast_gradients_agree_with_float32() -> None:
    grads = []
    for bf16 in (False, True):
        runtime = dataclasses.replace(RUNTIME, precision="bf16" if bf16 else "fp32")
        agent = DQNAgent(dataclasses.replace(TINY, batch_size=16), 6, seed=5, runtime=runtime)
        assert agent.tuning.variant.bf16 is bf16
        fill(agent, 60)
        loss, _, _ = agent._loss(agent.replay.sample(16))
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in agent.online.parameters()]))
    cosine = F.cosine_similarity(grads[0], grads[1], dim=0).item()
    assert cosine > 0.99, cosine


def test_observe_batch_counts_each_env_and_keeps_streams_apart() -> None:
    config = dataclasses.replace(TINY, learning_starts=8, batch_size=4, train_freq=2)
    agent = DQNAgent(config, 3, seed=0, num_envs=2, runtime=RUNTIME)
    rng = np.random.default_rng(0)
    obs = np.stack([random_obs(rng), random_obs(rng)])
    updates = 0
    for t in range(10):
        nxt = np.concatenate([obs[:, 1:], rng.integers(0, 256, (2, 1, 84, 84), dtype=np.uint8)], axis=1)
        actions = agent.act_batch(ObservationBatch(obs), agent.env_steps)
        assert actions.shape == (2,)
        updates += len(agent.observe_batch(ObservationBatch(obs), actions, np.zeros(2), ObservationBatch(nxt),
                                           np.zeros(2, bool), np.array([t == 9, t == 9])))
        obs = nxt
    assert agent.env_steps == 20 and agent.episodes == 2 and len(agent.replay) == 20
    assert updates == agent.updates == (20 - 8 + 1) // 2  # accrual from the 8th stored transition


def test_the_weight_averaged_policy_follows_the_online_weights_by_its_warmed_up_decay():
    agent = DQNAgent(dataclasses.replace(TINY, ema_decay=0.3), 3, seed=0, runtime=RUNTIME)
    fill(agent, 40)
    expected = {k: v.clone() for k, v in agent.ema.state_dict().items()}
    for update in range(1, 5):
        agent.update()
        online = agent.online.state_dict()
        decay = min(0.3, (1 + update) / (10 + update))  # 0.18, 0.25, 0.3, 0.3: the warm-up, then ema_decay
        expected = {k: decay * expected[k] + (1 - decay) * online[k] for k in expected}
    for k, v in agent.policy_net.state_dict().items():
        assert torch.allclose(v, expected[k], atol=1e-6)
    assert not torch.equal(agent.policy_net.state_dict()["trunk.0.weight"], agent.online.state_dict()["trunk.0.weight"])
    obs = Observation(random_obs(np.random.default_rng(1)))
    assert agent.policy().act(obs) == int(agent.q_values(obs, agent.ema).argmax())


def test_without_a_decay_the_policy_is_the_online_network_and_the_decay_must_be_below_one():
    agent = DQNAgent(TINY, 3, seed=0, runtime=RUNTIME)
    assert agent.ema is None and agent.policy_net is agent.online
    from policies.errors import ConfigError

    with pytest.raises(ConfigError, match="ema_decay"):
        AgentConfig(ema_decay=1.0)
