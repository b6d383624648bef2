"""Evaluate a policy on the reaching task: success rate and final distances, optional recording."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from policies.policy import Observation, Policy, as_policy
from reach_stack.env import ReachEnv
from reach_stack.media import annotate
from reach_stack.rollout import rollout


@dataclass
class EvalResult:
    """Per-episode final distances [m] and success flags; recorded RGB frames per episode."""

    final_distances_m: np.ndarray
    successes: np.ndarray
    episode_lengths: np.ndarray
    returns: np.ndarray
    videos: list[list[np.ndarray]] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        """Fraction of episodes that ended within the success threshold."""
        return float(np.mean(self.successes)) if self.successes.size else 0.0

    def summary(self) -> dict[str, float]:
        """Success rate and final distance statistics in cm (mean, median, p90)."""
        d_cm = self.final_distances_m * 100.0
        return {
            "episodes": int(d_cm.size),
            "success_rate": round(self.success_rate, 4),
            "final_distance_cm_mean": round(float(np.mean(d_cm)), 3),
            "final_distance_cm_median": round(float(np.median(d_cm)), 3),
            "final_distance_cm_p90": round(float(np.percentile(d_cm, 90)), 3),
            "mean_return": round(float(np.mean(self.returns)), 3),
            "mean_episode_length": round(float(np.mean(self.episode_lengths)), 2),
        }


def evaluate(
    policy: Policy | Callable[[Observation], int],
    env: ReachEnv,
    episodes: int,
    seed: int,
    record_episodes: int = 0,
    record_size_px: int = 240,
) -> EvalResult:
    """Run `episodes` episodes of `policy` (episode i from seed `seed + i`, through `rollout`); record
    annotated RGB frames of the first `record_episodes` (the world's recording view, never the policy's
    camera; none where the world has no recording view). A plain `obs -> action` function is a policy too."""
    policy = as_policy(policy)
    finals, successes, lengths, returns, videos = [], [], [], [], []
    for ep in range(episodes):
        frame = partial(_frame, size_px=record_size_px, episode=ep) if ep < record_episodes else None
        episode = rollout(env, policy, seed + ep, frame=frame)
        if frame is not None:
            videos.append(episode.frames)
        finals.append(episode.final_distance_m)
        successes.append(episode.success)
        lengths.append(episode.steps)
        returns.append(episode.total_reward)
    return EvalResult(np.asarray(finals), np.asarray(successes, bool), np.asarray(lengths),
                      np.asarray(returns), videos)


def _frame(env: ReachEnv, info: dict, size_px: int, episode: int) -> np.ndarray | None:
    image = env.world.record(size_px, size_px)
    if image is None:
        return None
    text = f"ep {episode} step {info['steps']} d={info['distance_m'] * 100:.1f}cm"
    return annotate(image, text + (" REACHED" if info["success"] else ""))
