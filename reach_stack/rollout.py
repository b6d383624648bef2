"""One episode loop: `rollout(env, policy, seed)`, for training's evaluation, `eval`, `deploy`, the demo and
the experiments alike.

reset the env (seed, optional target) -> reset the policy -> act, step, until the env ends the episode:
the policy's stop, the simulator oracle where the env was made with one, or the step limit.
A HAL fault or a camera failure stops the arm and ends the episode (its
`ended_by` says so); errors of the policy itself (NaN Q-values, a wrong observation) propagate.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hal.errors import ArmFaultError, CameraError, HalError
from hal.types import ArmStatus
from policies.policy import Policy
from reach_stack.env import ReachEnv

log = logging.getLogger(__name__)

FrameFn = Callable[[ReachEnv, dict[str, Any]], np.ndarray | None]
"""(env, the step's info) -> an RGB frame of the recording view (None: the world has none; nothing kept)."""
StatusFn = Callable[[int, dict[str, Any]], None]
"""(steps so far, the step's info) -> None: live progress (a status line)."""

STOP, REACHED, STEP_LIMIT, FAULT = "stop", "reached", "step limit", "fault"
"""How an episode ended: the policy's stop, the oracle's (the true distance fell below the threshold), the
step limit, a fault."""


@dataclass
class Episode:
    """One episode. Distances [m] are the env's world's: the simulator's truth in simulation and on the mock
    plant, the nominal model's estimate on a real arm (`ground_truth` says which); `distances_m` has one
    entry after the reset and one per step. `ended_by`: "stop" (the policy's), "reached" (the oracle's),
    "step limit" or "fault: why". `success` is the env's (`reach_stack.env`: at the policy's stop where it
    can stop); `first_passage` whether the distance was below the threshold at any step (what an oracle stop
    would have counted). `seconds`: wall time from the reset to the end."""

    final_distance_m: float
    success: bool
    steps: int
    total_reward: float
    ended_by: str
    distances_m: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    ground_truth: bool = True
    first_passage: bool = False
    seconds: float = 0.0

    @property
    def faulted(self) -> bool:
        """Whether a fault ended it (the arm was stopped)."""
        return self.ended_by.startswith(FAULT)


def rollout(env: ReachEnv, policy: Policy, seed: int, *, target_m: np.ndarray | None = None,
            frame: FrameFn | None = None, status: StatusFn | None = None) -> Episode:
    """Run one episode of `policy` on `env` from `env.reset(seed=seed)` (at `target_m` [m] when given).

    `frame`: record a frame after the reset and after every step (a None frame is not kept). `status`: called
    after every step.
    Raises what the policy raises (PolicyError); HAL and camera errors end the episode instead.
    """
    info: dict[str, Any] = {"distance_m": float("nan"), "success": False}  # if the move home faults
    frames: list[np.ndarray] = []
    distances: list[float] = []
    steps, total, ended_by, passed = 0, 0.0, STEP_LIMIT, False
    start = time.perf_counter()
    try:
        obs, info = env.reset(seed=seed, options=None if target_m is None else {"target_m": target_m})
        policy.reset()
        distances.append(float(info["distance_m"]))
        _record(frames, frame, env, info)
        while True:
            obs, reward, terminated, truncated, info = env.step(policy.act(obs))
            steps += 1
            total += float(reward)
            distances.append(float(info["distance_m"]))
            passed = passed or bool(info["within_threshold"])
            _record(frames, frame, env, info)
            if status is not None:
                status(steps, info)
            if terminated or truncated:
                ended_by = (STOP if info["stopped"] else REACHED) if terminated else STEP_LIMIT
                break
    except (ArmFaultError, CameraError, HalError) as exc:
        if env.arm.status is ArmStatus.ACTIVE:
            env.arm.stop(f"episode: {exc}")
        ended_by = f"{FAULT}: {exc}"
        log.error("episode stopped: %s", exc)
    truth = bool(info["ground_truth"]) if "ground_truth" in info else env.world.true_distance_m() is not None
    return Episode(float(info["distance_m"]), bool(info["success"]), steps, total, ended_by, distances, frames,
                   truth, passed, time.perf_counter() - start)


def _record(frames: list[np.ndarray], frame: FrameFn | None, env: ReachEnv, info: dict[str, Any]) -> None:
    image = frame(env, info) if frame is not None else None
    if image is not None:
        frames.append(image)
