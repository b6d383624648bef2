"""The agent keeps its optimizer state out of the subnormal floats, without changing the process's arithmetic."""

import dataclasses

import numpy as np
import torch

from policies.agent import DQNAgent
from policies.numerics import SWEEP_EVERY_UPDATES, count_subnormals, optimizer_moments, zero_subnormals_
from policies.observation import Observation
from policies.presets import get_preset
from policies.runtime import RuntimeConfig

RUNTIME = RuntimeConfig(threads=1)
"""How the agents of these tests compute."""

SUBNORMAL = float(np.float32(1e-39))


def test_zero_subnormals_clears_only_values_below_the_smallest_normal():
    # smallest subnormal (from its bits), a subnormal of each sign, the smallest normal, ordinary values
    t = torch.cat([torch.tensor([1], dtype=torch.int32).view(torch.float32),
                   torch.tensor([SUBNORMAL, -SUBNORMAL, 1.1754944e-38, -2.0, 0.0])])
    assert count_subnormals([t]) == 3
    zero_subnormals_([t])
    assert count_subnormals([t]) == 0
    assert t.tolist() == [0.0, 0.0, 0.0, float(np.float32(1.1754944e-38)), -2.0, 0.0]


def _updated_agent(sweep: bool) -> DQNAgent:
    config = dataclasses.replace(get_preset("fast"), aux_weight=0.0, batch_size=4,
                                 learning_starts=8, replay_capacity=100)
    agent = DQNAgent(config, 6, sweep_subnormals=sweep, runtime=RUNTIME)
    rng = np.random.default_rng(0)
    obs = Observation(np.repeat(rng.integers(0, 256, (1, 84, 84), dtype=np.uint8), 4, axis=0))  # a first stack
    for _ in range(12):
        agent.replay.add(obs, int(rng.integers(6)), 0.0, obs, False, True)  # one-step episodes
    agent.update()
    for moment in optimizer_moments(agent.optimizer):  # plant subnormals, as long runs grow them
        moment[..., :1] = SUBNORMAL
    while agent.updates % SWEEP_EVERY_UPDATES:
        agent.update()
    return agent


def test_an_agent_sweeps_subnormal_optimizer_moments_to_zero_every_few_updates():
    assert count_subnormals(optimizer_moments(_updated_agent(sweep=True).optimizer)) == 0
    # left alone they stay
    assert count_subnormals(optimizer_moments(_updated_agent(sweep=False).optimizer)) > 0


def test_training_leaves_the_processs_floating_point_arithmetic_as_it_was():
    _updated_agent(sweep=True)
    big = torch.from_numpy(np.full(1 << 20, SUBNORMAL, dtype=np.float32))
    assert torch.count_nonzero(big * 1.0).item() == big.numel()  # no flush-to-zero mode was switched on
    assert np.float64(1e-310) * 1.0 != 0.0
