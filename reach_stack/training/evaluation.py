"""Evaluation during training: the greedy policy and the same behind the revisit guard from one set of
rollouts, and the figures a run records of them.

The guard (policies.revisit) acts exactly as the greedy policy until it first revises an action: an episode
it never revised is, step for step, the greedy episode of the same seed (each episode starts from
`env.reset(seed=...)`, so its course depends on its seed and the policy only). Only the episodes the guard
revised are rolled out again, greedily, from their seeds. A weight-averaged run's online network is a third
policy with episodes of its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from policies.policy import QNetworkPolicy
from reach_stack.env import ReachEnv
from reach_stack.evaluate import EvalResult
from reach_stack.policy_files import revisit_guarded
from reach_stack.rollout import Episode, rollout
from reach_stack.seeds import SeedStream


@dataclass(frozen=True)
class GreedyAndGuarded:
    """One policy's evaluation, greedy and behind the revisit guard, on the same seeds; `rollouts`: the
    episodes run for both (the guarded ones, plus a greedy one for each episode the guard revised)."""

    greedy: EvalResult
    guarded: EvalResult
    rollouts: int


def greedy_and_guarded(policy: QNetworkPolicy, env: ReachEnv, episodes: int, stream: SeedStream) -> GreedyAndGuarded:
    """`policy` greedy and behind the revisit guard (`reach_stack.policy_files.revisit_guarded`) on episodes
    0..episodes-1 of `stream`; the greedy episode is rolled out only where the guard revised an action.
    Raises what the policy raises (NonFiniteError for NaN Q-values)."""
    guard = revisit_guarded(policy, env)
    greedy: list[Episode] = []
    guarded: list[Episode] = []
    for ep in range(episodes):
        seed = stream.seed(ep)
        guarded.append(rollout(env, guard, seed))
        greedy.append(guarded[-1] if guard.revised == 0 else rollout(env, policy, seed))
    rollouts = episodes + sum(g is not h for g, h in zip(greedy, guarded, strict=True))
    return GreedyAndGuarded(EvalResult.of_episodes(greedy, stream), EvalResult.of_episodes(guarded, stream), rollouts)


@dataclass(frozen=True)
class TrainingEval:
    """The figures of one evaluation during training.

    `summary`: the greedy policy's (`EvalResult.summary`), the threshold it was judged at
    (`success_threshold_cm`) and the guarded policy's `guarded_success_rate` and
    `guarded_final_distance_cm_mean`. `online`: the online network's `online_success_rate` and
    `online_final_distance_cm_mean` ({} without a weight average). `rollouts`: episodes run in all.
    """

    summary: dict[str, Any]
    online: dict[str, float] = field(default_factory=dict)
    rollouts: int = 0


def evaluate_during_training(policy: QNetworkPolicy, online: QNetworkPolicy | None, env: ReachEnv, episodes: int,
                             stream: SeedStream, threshold_m: float) -> TrainingEval:
    """One evaluation: `policy` greedy and guarded on `episodes` episodes of `stream` (`greedy_and_guarded`),
    and `online` (the online network beside a weight-averaged `policy`; None: none) greedy on the same seeds,
    judged at the success threshold `threshold_m` [m] the env holds."""
    both = greedy_and_guarded(policy, env, episodes, stream)
    summary = {**both.greedy.summary(), "success_threshold_cm": round(100 * threshold_m, 3),
               **_headline(both.guarded, "guarded")}
    if online is None:
        return TrainingEval(summary, {}, both.rollouts)
    online_runs = [rollout(env, online, stream.seed(ep)) for ep in range(episodes)]
    return TrainingEval(summary, _headline(EvalResult.of_episodes(online_runs, stream), "online"),
                        both.rollouts + episodes)


def _headline(result: EvalResult, prefix: str) -> dict[str, float]:
    """`{prefix}_success_rate` and `{prefix}_final_distance_cm_mean` of `result`."""
    summary = result.summary()
    return {f"{prefix}_success_rate": summary["success_rate"],
            f"{prefix}_final_distance_cm_mean": summary["final_distance_cm_mean"]}
