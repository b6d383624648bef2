"""The supervisor: each tick decides whether the learned policy or the IK fallback commands the arm.

A small state machine with two drivers, POLICY and FALLBACK, that returns a `policies.command.Command`
each tick and never moves the arm itself: it reads the arm (`ArmView`: status, goal, measured joints) and
the episode loop (`reach_stack.rollout`) applies the command through the `hal.Arm` front. A policy tick
commands the policy's action index (`Command.act`, the stop included); a fallback tick the IK fallback's
capped joint delta (`Command.joint_delta`, `done` on the IK goal's last step); a hold commands nothing
(`Command.hold`, with the reason). It starts with the policy and hands over to the fallback — within the
same tick — on the first of these triggers:

- the camera frame is missing or stale (the tick receives a hal CameraError, or None);
- the policy's Q-values are not all finite (or the policy raises NonFiniteError);
- no progress: the model's ee-to-target distance has not improved by `min_progress_m` for
  `no_progress_ticks` policy ticks;
- a user request (`request_fallback()`).

The hand-over is latched (the fallback finishes the reach; `reset()` gives the policy back). While the
arm is not ACTIVE (stopped, faulted, disabled) the supervisor never switches and commands a hold, and a
pending trigger acts once the arm is active again. Without a target (the tracker lost it) the fallback
holds too. Every switch is logged (logging WARNING) and kept in `events`.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hal.errors import CameraError
from hal.types import ArmStatus
from policies.command import ArmView, Command, Seen
from policies.errors import ConfigError, NonFiniteError
from policies.fallback import FallbackCommand, IKFallback
from policies.observation import Observation

logger = logging.getLogger(__name__)


class Driver(enum.Enum):
    """Who moves the arm."""

    POLICY = "policy"
    FALLBACK = "fallback"


@dataclass(frozen=True)
class SupervisorConfig:
    """no_progress_ticks: policy ticks without improvement before the fallback takes over (0: off).
    min_progress_m: how much the distance [m] must shrink to count as progress. Raises ConfigError for a
    negative value."""

    no_progress_ticks: int = 25
    min_progress_m: float = 0.005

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
    """What one tick decided. command: what the episode loop applies. driver: who commands (or would have,
    when held). switched: this tick handed over (reason: the trigger). fallback: the fallback's report of
    its command. q_values: the policy output, when it ran."""

    tick: int
    driver: Driver
    command: Command
    switched: bool = False
    reason: str | None = None
    fallback: FallbackCommand | None = None
    q_values: np.ndarray | None = field(default=None, repr=False)

    @property
    def action(self) -> int | None:
        """The policy's action index (policy ticks), else None."""
        return self.command.action

    @property
    def held(self) -> bool:
        """Whether the tick commands nothing (`reason` says why)."""
        return self.command.holds


PolicyFn = Callable[[Observation], np.ndarray]


class Supervisor:
    """Policy or fallback, per tick; a `policies.command.Commander` the episode loop drives.

    policy_fn(observation) -> Q-values (one per action); the policy's command is their argmax.
    """

    def __init__(self, policy_fn: PolicyFn, fallback: IKFallback, config: SupervisorConfig | None = None) -> None:
        self.policy_fn = policy_fn
        self.fallback = fallback
        self.config = config or SupervisorConfig()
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

    def command(self, seen: Seen, arm: ArmView, target_m: np.ndarray | None) -> Command:
        """The tick's command (`tick(...).command`; the Commander protocol)."""
        return self.tick(seen, arm, target_m).command

    # ------------------------------------------------------------------ triggers
    def _progress_trigger(self, arm: ArmView, target: np.ndarray | None) -> str | None:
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

    def _switch(self, reason: str) -> SwitchEvent:
        event = SwitchEvent(self.tick_count, self.driver, Driver.FALLBACK, reason)
        self.events.append(event)
        logger.warning("tick %d: %s -> %s: %s", event.tick, event.source.value, event.target.value, reason)
        self.driver = Driver.FALLBACK
        return event

    # ------------------------------------------------------------------ the tick
    def tick(self, seen: Seen | None, arm: ArmView, target_m: np.ndarray | None) -> Decision:
        """Decide one tick; moves nothing (the caller applies `Decision.command`).

        `seen`: the stacked observation, or the CameraError the camera raised (None: no frame). `target_m`:
        the target [m] from the world or the tracker, None when lost. Errors other than CameraError passed
        in are re-raised; so are the policy function's.
        """
        self.tick_count += 1
        if isinstance(seen, BaseException) and not isinstance(seen, CameraError):
            raise seen
        if arm.status is not ArmStatus.ACTIVE:
            why = f"arm {arm.status.value}" + (f": {arm.fault_reason}" if arm.fault_reason else "")
            hold = Command.hold(f"holding, {why}", self.driver.value)
            return Decision(self.tick_count, self.driver, hold, reason=hold.reason)
        target = None if target_m is None else np.asarray(target_m, dtype=np.float64)
        switched = None
        if self.driver is Driver.POLICY:
            decision, switched = self._policy_tick(seen, arm, target)
            if decision is not None:
                return decision
        return self._fallback_tick(arm, target, switched)

    def _policy_tick(self, seen: Seen | None, arm: ArmView, target: np.ndarray | None
                     ) -> tuple[Decision | None, SwitchEvent | None]:
        """The policy's command, or the switch (no decision: the fallback commands this tick)."""
        q_values = None
        reason = self._user_reason
        if reason is None and (seen is None or isinstance(seen, CameraError)):
            reason = f"camera frame missing: {seen}" if seen is not None else "camera frame missing"
        if reason is None:
            try:
                q_values = np.asarray(self.policy_fn(seen), dtype=np.float64)
            except NonFiniteError as exc:  # a policy that checks its own output
                reason = f"non-finite Q-values: {exc}"
            else:
                if q_values.size == 0 or not np.all(np.isfinite(q_values)):
                    reason = f"non-finite Q-values {np.round(q_values, 3).tolist()}"
        if reason is None:
            reason = self._progress_trigger(arm, target)
        if reason is not None:
            self._user_reason = None
            return None, self._switch(reason)
        command = Command.act(int(np.argmax(q_values)), Driver.POLICY.value)
        return Decision(self.tick_count, Driver.POLICY, command, q_values=q_values), None

    def _fallback_tick(self, arm: ArmView, target: np.ndarray | None, switched: SwitchEvent | None) -> Decision:
        reason = switched.reason if switched else None
        source = Driver.FALLBACK.value
        if target is None:
            hold = Command.hold(reason or "holding, no target (tracker lost it)", source)
            return Decision(self.tick_count, Driver.FALLBACK, hold, switched=switched is not None,
                            reason=hold.reason)
        report = self.fallback.command(arm, target)
        command = Command.joint_delta(report.delta_rad, done=report.done, source=source)
        return Decision(self.tick_count, Driver.FALLBACK, command, switched=switched is not None, reason=reason,
                        fallback=report)
