"""The training loop's parts (reach_stack.training): one evaluation pass for the greedy and guarded figures,
the threshold curriculum, the best-checkpoint bar and the run clock."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import torch

from hal.open_arm import ArmSpec, open_arm
from policies.networks import get_network
from policies.policy import QNetworkPolicy
from reach_stack.env import ReachEnv
from reach_stack.evaluate import evaluate
from reach_stack.policy_files import revisit_guarded
from reach_stack.seeds import Purpose, SeedStream
from reach_stack.train import TrainConfig, reach_config, robot_description
from reach_stack.training.best import BestBar
from reach_stack.training.clock import RunClock
from reach_stack.training.curriculum import CURRICULUM_FACTOR, ThresholdCurriculum
from reach_stack.training.evaluation import greedy_and_guarded


def _summaries(result) -> list[tuple]:
    return list(zip(result.final_distances_m.tolist(), result.successes.tolist(), result.episode_lengths.tolist(),
                    result.returns.tolist(), result.ended_by, strict=True))


def test_one_pass_gives_the_figures_of_separate_greedy_and_guarded_evaluations() -> None:
    config = TrainConfig(targets="random", seed=1)
    short = dataclasses.replace(reach_config(config), max_steps=25)  # short episodes: the test takes seconds
    env = ReachEnv(arm=open_arm(robot_description(config), ArmSpec(backend="sim", motion="direct")), config=short)
    try:
        torch.manual_seed(0)
        policy = QNetworkPolicy(get_network("drl1", int(env.action_space.n), env.observation_spec))
        stream, episodes = SeedStream(Purpose.TRAIN_EVAL, 1), 3
        both = greedy_and_guarded(policy, env, episodes, stream)
        greedy = evaluate(policy, env, episodes, seed=stream)
        guarded = evaluate(revisit_guarded(policy, env), env, episodes, seed=stream)
    finally:
        env.close()
    assert _summaries(both.greedy) == _summaries(greedy)
    assert _summaries(both.guarded) == _summaries(guarded)
    assert episodes <= both.rollouts <= 2 * episodes


def test_the_curriculum_tightens_after_a_full_successful_epoch_only() -> None:
    curriculum = ThresholdCurriculum(0.02, 0.005)
    assert curriculum.after_epoch(1.0, full_epoch=False) is None and curriculum.threshold_m == 0.02
    assert curriculum.after_epoch(0.5, full_epoch=True) is None
    assert curriculum.after_epoch(math.nan, full_epoch=True) is None  # no episode ended
    assert curriculum.after_epoch(0.9, full_epoch=True) == pytest.approx(0.02 * CURRICULUM_FACTOR)
    assert not curriculum.at_final
    curriculum.threshold_m = 0.0055
    assert curriculum.after_epoch(1.0, full_epoch=True) == 0.005 and curriculum.at_final
    assert ThresholdCurriculum(0.02).after_epoch(1.0, full_epoch=True) is None


def test_the_best_bar_holds_a_tighter_judged_best_until_the_run_reaches_its_threshold() -> None:
    bar = BestBar(success=0.5, kept_above_m=0.01)
    assert not bar.beats(1.0, threshold_m=0.02) and bar.beats(0.6, threshold_m=0.01) and not bar.beats(0.5, 0.01)
    bar.tightened()
    assert bar.beats(0.0, threshold_m=0.01)


def test_the_run_clock_keeps_evaluation_out_of_training_time() -> None:
    clock = RunClock(wall_before_s=10.0, train_wall_before_s=4.0)
    with clock.evaluating():
        time.sleep(0.05)
    assert clock.wall_s() >= 10.05 and clock.train_wall_s() < 4.0 + 0.04
    assert clock.wall_s() - clock.train_wall_s() == pytest.approx(6.0 + 0.05, abs=0.03)
    rate = clock.epoch_steps_per_s(100)
    assert np.isfinite(rate) and rate > 100 / 0.04  # the sleep inside evaluating() is not training time
