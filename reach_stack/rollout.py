"""One episode loop: `rollout(env, policy, seed)`, for training's evaluation, `eval`, `deploy` (with or without
the IK supervisor), the demo and the experiments alike.

reset the env (seed, optional target) -> reset the decider -> each tick: the decider's `Command` for what the
camera gave (the env's observation as a typed `policies.observation.Observation`, `Observation.from_gym`),
`ReachEnv.apply` it through the arm front, read the camera; until the env ends the episode: the
policy's stop, a commander's declared end (the IK fallback's "done"), the simulator oracle where the env was
made with one, or the step limit.

The decider is a `policies.policy.Policy` (its action each tick) or a `policies.command.Commander` (the
supervisor: an action, a joint delta or a hold). A camera failure is handed to the decider as what it saw: a
policy raises it, the supervisor hands over to its fallback. A HAL fault, a camera failure the decider raises,
or a hold on an arm that is not active ends the episode as a fault and stops the arm (`ended_by` says so);
errors of the policy itself (NaN Q-values, a wrong observation) propagate.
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
from policies.command import Command, Commander, Seen, as_commander
from policies.observation import Observation
from policies.policy import Policy
from reach_stack.env import ReachEnv

log = logging.getLogger(__name__)

FrameFn = Callable[[ReachEnv, dict[str, Any]], np.ndarray | None]
"""(env, the step's info) -> an RGB frame of the recording view (None: the world has none; nothing kept)."""
StatusFn = Callable[[int, dict[str, Any]], None]
"""(steps so far, the step's info) -> None: live progress (a status line)."""

STOP, REACHED, STEP_LIMIT, FAULT, DONE = "stop", "reached", "step limit", "fault", "done"
"""How an episode ended: the policy's stop, the oracle's (the true distance fell below the threshold), the
step limit, a fault; a commander's declared end reads "<source> done" ("fallback done"), an oracle end under a
command of another source than the policy "reached (<source>)"."""


@dataclass
class Episode:
    """One episode. Distances [m] are the env's world's: the simulator's truth in simulation and on the mock
    plant, the nominal model's estimate on a real arm (`ground_truth` says which); `distances_m` has one
    entry after the reset and one per step. `ended_by`: "stop" (the policy's), "reached" (the oracle's;
    "reached (fallback)" under the fallback's command), "fallback done" (the IK fallback's declared end),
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


def rollout(env: ReachEnv, policy: Policy | Commander, seed: int, *, target_m: np.ndarray | None = None,
            frame: FrameFn | None = None, status: StatusFn | None = None) -> Episode:
    """Run one episode of `policy` (a Policy, or a Commander such as the IK supervisor) on `env` from
    `env.reset(seed=seed)` (at `target_m` [m] when given).

    `frame`: record a frame after the reset and after every step (a None frame is not kept). `status`: called
    after every step.
    Raises what the policy raises (PolicyError); HAL and camera errors end the episode instead.
    """
    decider = as_commander(policy)
    info: dict[str, Any] = {"distance_m": float("nan"), "success": False}  # if the move home faults
    frames: list[np.ndarray] = []
    distances: list[float] = []
    steps, total, ended_by, passed = 0, 0.0, STEP_LIMIT, False
    start = time.perf_counter()
    try:
        first, info = env.reset(seed=seed, options=None if target_m is None else {"target_m": target_m})
        seen: Seen = Observation.from_gym(first)
        decider.reset()
        distances.append(float(info["distance_m"]))
        _record(frames, frame, env, info)
        while True:
            command = decider.command(seen, env.arm, info["target_m"])
            if command.holds and env.arm.status is not ArmStatus.ACTIVE:
                ended_by = f"{FAULT}: {command.reason}"
                break
            outcome = env.apply(command)
            info = outcome.info
            seen = _observe(env)
            steps += 1
            total += outcome.reward
            distances.append(float(info["distance_m"]))
            passed = passed or bool(info["within_threshold"])
            _record(frames, frame, env, info)
            if status is not None:
                status(steps, info)
            if outcome.terminated or outcome.truncated:
                ended_by = _ending(env, command, info) if outcome.terminated else STEP_LIMIT
                break
    except (ArmFaultError, CameraError, HalError) as exc:
        if env.arm.status is ArmStatus.ACTIVE:
            env.arm.stop(f"episode: {exc}")
        ended_by = f"{FAULT}: {exc}"
        log.error("episode stopped: %s", exc)
    truth = bool(info["ground_truth"]) if "ground_truth" in info else env.world.true_distance_m() is not None
    return Episode(float(info["distance_m"]), bool(info["success"]), steps, total, ended_by, distances, frames,
                   truth, passed, time.perf_counter() - start)


def _observe(env: ReachEnv) -> Seen:
    """The next observation, or the CameraError the camera raised (the decider sees it next tick)."""
    try:
        return Observation.from_gym(env.observe())
    except CameraError as exc:
        return exc


def _ending(env: ReachEnv, command: Command, info: dict[str, Any]) -> str:
    """How a terminated episode ended: the policy's stop, the oracle, or the commander's declared end."""
    if info["stopped"]:
        return STOP
    if info["within_threshold"] and env.config.terminate_on_success:
        return REACHED if command.source == "policy" else f"{REACHED} ({command.source})"
    return f"{command.source} {DONE}"


def _record(frames: list[np.ndarray], frame: FrameFn | None, env: ReachEnv, info: dict[str, Any]) -> None:
    image = frame(env, info) if frame is not None else None
    if image is not None:
        frames.append(image)
