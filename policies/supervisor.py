"""The supervisor: each tick decides whether the learned policy or the IK fallback drives.

A small state machine with two drivers, POLICY and FALLBACK. It starts with the policy and hands
over to the fallback — within the same tick — on the first of these triggers:

- the camera frame is missing or stale (the tick receives a hal CameraError, or None);
- the policy's Q-values are not all finite;
- no progress: the model's ee-to-target distance has not improved by `min_progress_m` for
  `no_progress_ticks` policy ticks;
- a user request (`request_fallback()`).

The hand-over is latched (the fallback finishes the reach; `reset()` gives the policy back). While the
arm is not ACTIVE (stopped, faulted, disabled) the supervisor never switches and sends nothing: the
tick is a hold, and a pending trigger acts once the arm is active again. Without a target (the tracker
lost it) the fallback holds too. Every switch is logged (logging WARNING) and kept in `events`.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hal.arm import Arm
from hal.errors import ArmFaultError, CameraError
from hal.types import ArmStatus
from policies.errors import ConfigError
from policies.fallback import FallbackStep, IKFallback

logger = logging.getLogger(__name__)


class Driver(enum.Enum):
    """Who moves the arm."""

    POLICY = "policy"
    FALLBACK = "fallback"


@dataclass(frozen=True)
class SupervisorConfig:
    """no_progress_ticks: policy ticks without improvement before the fallback takes over (0: off).
    min_progress_m: how much the distance must shrink to count as progress. settle_timeout_s: settle
    limit after a policy action (arm time)."""

    no_progress_ticks: int = 25
    min_progress_m: float = 0.005
    settle_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if self.no_progress_ticks < 0:
            raise ConfigError(f"SupervisorConfig.no_progress_ticks must be >= 0, got {self.no_progress_ticks}")
        if not (np.isfinite(self.min_progress_m) and self.min_progress_m >= 0):
            raise ConfigError(f"SupervisorConfig.min_progress_m must be >= 0, got {self.min_progress_m}")


@dataclass(frozen=True)
class SwitchEvent:
    """A hand-over: at `tick`, from one driver to the other, and why."""

    tick: int
    source: Driver
    target: Driver
    reason: str


@dataclass(frozen=True)
class Decision:
    """What one tick did. driver: who drove (or would have, when held). action: the policy's action
    index (policy ticks). applied_rad: the joint delta applied (None when nothing was sent). held: no
    command this tick, `reason` says why. switched: this tick handed over (reason: the trigger).
    fallback: the fallback's step report. q_values: the policy output, when it ran."""

    tick: int
    driver: Driver
    action: int | None = None
    applied_rad: np.ndarray | None = None
    held: bool = False
    switched: bool = False
    reason: str | None = None
    fallback: FallbackStep | None = None
    q_values: np.ndarray | None = field(default=None, repr=False)


PolicyFn = Callable[[np.ndarray], np.ndarray]
ActionDelta = Callable[[int], np.ndarray]


class Supervisor:
    """Policy or fallback, per tick.

    policy_fn(observation) -> Q-values (one per action). action_delta(action) -> joint delta [rad]
    (length n_joints) that the supervisor sends for the chosen action; without it, policy ticks only
    decide (the caller applies `Decision.action`).
    """

    def __init__(self, policy_fn: PolicyFn, fallback: IKFallback, config: SupervisorConfig | None = None,
                 action_delta: ActionDelta | None = None) -> None:
        self.policy_fn = policy_fn
        self.fallback = fallback
        self.config = config or SupervisorConfig()
        self.action_delta = action_delta
        self.events: list[SwitchEvent] = []
        self.reset()

    def reset(self) -> None:
        """New episode: the policy drives, progress and pending requests are forgotten (events kept)."""
        self.driver = Driver.POLICY
        self.tick_count = 0
        self._user_reason: str | None = None
        self._best_m = np.inf
        self._stale_ticks = 0
        self.fallback.reset()

    def request_fallback(self, reason: str = "user request") -> None:
        """Ask for the fallback; it takes over at the next tick where the arm is active."""
        self._user_reason = reason

    # ------------------------------------------------------------------ triggers
    def _progress_trigger(self, arm: Arm, target: np.ndarray | None) -> str | None:
        if target is None or self.config.no_progress_ticks == 0:
            return None
        distance = self.fallback.distance_m(arm.read_state().positions_rad, target)
        if distance < self._best_m - self.config.min_progress_m or not np.isfinite(self._best_m):
            self._best_m, self._stale_ticks = distance, 0
            return None
        self._stale_ticks += 1
        if self._stale_ticks >= self.config.no_progress_ticks:
            return (f"no progress for {self._stale_ticks} ticks (distance {distance:.3f} m, best "
                    f"{self._best_m:.3f} m)")
        return None

    def _switch(self, reason: str) -> None:
        event = SwitchEvent(self.tick_count, self.driver, Driver.FALLBACK, reason)
        self.events.append(event)
        logger.warning("tick %d: %s -> %s: %s", event.tick, event.source.value, event.target.value, reason)
        self.driver = Driver.FALLBACK

    # ------------------------------------------------------------------ the tick
    def tick(self, observation_or_error: np.ndarray | BaseException | None, arm: Arm,
             target_m: np.ndarray | None) -> Decision:
        """Decide and act for one tick.

        `observation_or_error`: the stacked observation, or the CameraError the camera raised (None:
        no frame). `target_m`: the target [m] from the sim or the tracker, None when lost.
        Errors other than CameraError passed in are re-raised. Arm faults during the tick make it a hold.
        """
        self.tick_count += 1
        if isinstance(observation_or_error, BaseException) and not isinstance(observation_or_error, CameraError):
            raise observation_or_error
        if arm.status is not ArmStatus.ACTIVE:
            why = f"arm {arm.status.value}" + (f": {arm.fault_reason}" if arm.fault_reason else "")
            return Decision(self.tick_count, self.driver, held=True, reason=f"holding, {why}")
        target = None if target_m is None else np.asarray(target_m, dtype=np.float64)
        try:
            if self.driver is Driver.POLICY:
                decision = self._policy_tick(observation_or_error, arm, target)
                if decision is not None:
                    return decision
            return self._fallback_tick(arm, target, switched=self.events[-1] if self._just_switched() else None)
        except ArmFaultError as exc:
            return Decision(self.tick_count, self.driver, held=True, reason=f"holding, arm faulted: {exc}")

    def _just_switched(self) -> bool:
        return bool(self.events) and self.events[-1].tick == self.tick_count

    def _policy_tick(self, obs: np.ndarray | BaseException | None, arm: Arm, target: np.ndarray | None
                     ) -> Decision | None:
        """Run the policy, or switch (returns None: the fallback drives this tick)."""
        q_values = None
        reason = self._user_reason
        if reason is None and (obs is None or isinstance(obs, BaseException)):
            reason = f"camera frame missing: {obs}" if obs is not None else "camera frame missing"
        if reason is None:
            q_values = np.asarray(self.policy_fn(obs), dtype=np.float64)
            if q_values.size == 0 or not np.all(np.isfinite(q_values)):
                reason = f"non-finite Q-values {np.round(q_values, 3).tolist()}"
        if reason is None:
            reason = self._progress_trigger(arm, target)
        if reason is not None:
            self._user_reason = None
            self._switch(reason)
            return None
        action = int(np.argmax(q_values))
        applied = None
        if self.action_delta is not None:
            applied = arm.send_joint_delta(self.action_delta(action))
            arm.settle(timeout_s=self.config.settle_timeout_s)
        return Decision(self.tick_count, Driver.POLICY, action=action, applied_rad=applied, q_values=q_values)

    def _fallback_tick(self, arm: Arm, target: np.ndarray | None, switched: SwitchEvent | None) -> Decision:
        reason = switched.reason if switched else None
        if target is None:
            return Decision(self.tick_count, Driver.FALLBACK, held=True, switched=switched is not None,
                            reason=reason or "holding, no target (tracker lost it)")
        step = self.fallback.step(arm, target)
        return Decision(self.tick_count, Driver.FALLBACK, applied_rad=step.applied_rad,
                        switched=switched is not None, reason=reason, fallback=step)
