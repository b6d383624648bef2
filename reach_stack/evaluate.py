"""Evaluate a policy on the reaching task: success at its stop, how episodes ended, final distances, optional
recording.

Success is the env's (`reach_stack.env`): for a policy with a stop action, the distance at its stop is below
the threshold (an episode that reaches the step limit without a stop fails); for an env made with the
simulator oracle, the distance fell below it. The first-passage rate (below the threshold at any step, what
the oracle would have counted) is reported beside it for comparison.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from policies.policy import Observation, Policy, as_policy
from reach_stack.env import ReachEnv
from reach_stack.media import annotate
from reach_stack.rollout import FAULT, REACHED, STEP_LIMIT, STOP, Episode, rollout
from reach_stack.seeds import SeedStream

STOP_KINDS = {STOP: "policy", REACHED: "oracle", STEP_LIMIT: "step_limit", FAULT: "fault"}
"""The `stops` keys of a summary, by the rollout's `ended_by` (its part before ':' or ' ('); any other
ending, the IK fallback's "fallback done", counts as "fallback"."""


def stop_counts(ended_by: Iterable[str]) -> dict[str, int]:
    """How many episodes ended by each cause: policy (its stop), oracle, step_limit, fault, fallback."""
    counts = dict.fromkeys([*STOP_KINDS.values(), "fallback"], 0)
    for ended in ended_by:
        counts[STOP_KINDS.get(ended.split(":")[0].split(" (")[0], "fallback")] += 1
    return counts


@dataclass
class EvalResult:
    """Per-episode final distances [m] and success flags; recorded RGB frames per episode."""

    final_distances_m: np.ndarray
    successes: np.ndarray
    episode_lengths: np.ndarray
    returns: np.ndarray
    videos: list[list[np.ndarray]] = field(default_factory=list)
    ended_by: list[str] = field(default_factory=list)
    first_passages: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stream: SeedStream | None = None

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes (module docstring: at the policy's stop, where it stops)."""
        return float(np.mean(self.successes)) if self.successes.size else 0.0

    @classmethod
    def of_episodes(cls, runs: list[Episode], stream: SeedStream | None = None, recorded: int = 0) -> EvalResult:
        """The result of the episodes `runs` (from `stream`'s seeds), with the frames of the first `recorded`."""
        return cls(np.asarray([e.final_distance_m for e in runs]), np.asarray([e.success for e in runs], bool),
                   np.asarray([e.steps for e in runs]), np.asarray([e.total_reward for e in runs]),
                   [e.frames for e in runs[:recorded]], [e.ended_by for e in runs],
                   np.asarray([e.first_passage for e in runs], bool), np.asarray([e.seconds for e in runs]), stream)

    def stops(self) -> dict[str, int]:
        """How many episodes ended by each cause (`stop_counts`)."""
        return stop_counts(self.ended_by)

    def summary(self) -> dict[str, float]:
        """Success rate, how episodes ended, first-passage rate, final distances in cm (mean, median, p90),
        steps and seconds to the end, and the seed stream."""
        d_cm = self.final_distances_m * 100.0
        stopped = np.asarray([e == STOP for e in self.ended_by], bool)
        return {
            "episodes": int(d_cm.size),
            "success_rate": round(self.success_rate, 4),
            "stops": self.stops(),
            "first_passage_rate": round(float(np.mean(self.first_passages)), 4) if self.first_passages.size else 0.0,
            "final_distance_cm_mean": round(float(np.mean(d_cm)), 3),
            "final_distance_cm_median": round(float(np.median(d_cm)), 3),
            "final_distance_cm_p90": round(float(np.percentile(d_cm, 90)), 3),
            "mean_return": round(float(np.mean(self.returns)), 3),
            "mean_episode_length": round(float(np.mean(self.episode_lengths)), 2),
            "steps_to_stop_mean": _mean(self.episode_lengths[stopped]),
            "seconds_to_stop_mean": _mean(self.seconds[stopped], 4) if self.seconds.size else None,
            "seed_stream": None if self.stream is None else self.stream.describe(),
        }


def _mean(values: np.ndarray, digits: int = 2) -> float | None:
    return round(float(np.mean(values)), digits) if values.size else None


def evaluate(
    policy: Policy | Callable[[Observation], int],
    env: ReachEnv,
    episodes: int,
    seed: int | SeedStream,
    record_episodes: int = 0,
    record_size_px: int = 240,
) -> EvalResult:
    """Run `episodes` episodes of `policy` through `rollout`, episode i from `seed`'s stream (an int: the
    explicit seeds `seed + i`); record annotated RGB frames of the first `record_episodes` (the world's
    recording view, never the policy's camera; none where the world has no recording view). A plain
    `obs -> action` function is a policy too."""
    policy = as_policy(policy)
    stream = seed if isinstance(seed, SeedStream) else SeedStream.explicit(seed)
    runs: list[Episode] = []
    for ep in range(episodes):
        frame = partial(_frame, size_px=record_size_px, episode=ep) if ep < record_episodes else None
        runs.append(rollout(env, policy, stream.seed(ep), frame=frame))
    return EvalResult.of_episodes(runs, stream, record_episodes)


def _frame(env: ReachEnv, info: dict, size_px: int, episode: int) -> np.ndarray | None:
    image = env.world.record(size_px, size_px)
    if image is None:
        return None
    text = f"ep {episode} step {info['steps']} d={info['distance_m'] * 100:.1f}cm"
    mark = (" STOP" if info.get("stopped") else "") + (" REACHED" if info["success"] else "")
    return annotate(image, text + mark)
