"""Evaluate a policy on the reaching task: success rate and final distances, optional recording."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from reach_stack.env import ReachEnv
from reach_stack.media import annotate
from reach_stack.policy_files import reset_policy

PolicyFn = Callable[[np.ndarray], int]
"""Maps one (4, 84, 84) uint8 observation to an action index."""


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
    policy: PolicyFn,
    env: ReachEnv,
    episodes: int,
    seed: int,
    record_episodes: int = 0,
    record_size_px: int = 240,
) -> EvalResult:
    """Run `episodes` episodes of `policy` (reset at each start if it has per-episode memory); record
    RGB frames of the first `record_episodes`."""
    finals, successes, lengths, returns, videos = [], [], [], [], []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        reset_policy(policy)
        frames: list[np.ndarray] = []
        record = ep < record_episodes
        total, done, steps = 0.0, False, 0
        while not done:
            if record:
                frames.append(_frame(env, record_size_px, info, ep))
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total += reward
            steps += 1
            done = terminated or truncated
        if record:
            frames.append(_frame(env, record_size_px, info, ep))
            videos.append(frames)
        finals.append(info["distance_m"])
        successes.append(info["success"])
        lengths.append(steps)
        returns.append(total)
    return EvalResult(np.asarray(finals), np.asarray(successes, bool), np.asarray(lengths),
                      np.asarray(returns), videos)


def _frame(env: ReachEnv, size_px: int, info: dict, episode: int) -> np.ndarray:
    image = env.scene.render(size_px, size_px)
    text = f"ep {episode} step {info['steps']} d={info['distance_m'] * 100:.1f}cm"
    return annotate(image, text + (" REACHED" if info["success"] else ""))
