"""Jerk-limited joint motion: ruckig online trajectory generation at the control rate.

`JointSmoother` turns position goals into a stream of setpoints (one per control period
dt) that stay within the robot's position, velocity, acceleration and jerk limits. A new
goal mid-motion re-plans from the current streamed state, so position, velocity and
acceleration never jump. `brake()` decelerates to rest with ruckig's velocity interface.

Position limits: ruckig (community edition) does not enforce them, so every new plan is
checked against [lower, upper] before it is streamed and, if it would leave them, a
fallback plan is tried (per-joint time-optimal instead of time-synchronised; for a brake,
a position-interface stop at the limit). A state that no plan can bring to rest inside the
limits (e.g. measured moving fast at a limit) is clamped at the limit and reported in
`limit_hits` and a logging WARNING: keeping inside the limits wins over the jerk bound.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Synchronization,
    Trajectory,
)

from hal.errors import HalError, InvalidCommandError

log = logging.getLogger(__name__)

# Float slack when comparing a planned extremum with a limit [rad]; ruckig's own accuracy.
_PLAN_SLACK_RAD = 1e-9
# How far a streamed setpoint of a plan that was checked inside may pass a limit before it is
# hard-stopped [rad]: ruckig's step-by-step output strays a few 1e-9 rad beyond its analytic
# extrema (seen: -1.8e-9 on a stop exactly at a limit). Such setpoints are clipped, not stopped;
# one micro-radian is far below any encoder's resolution.
_STREAM_SLACK_RAD = 1e-6
# Relative margin that keeps a sanitised start state strictly inside ruckig's feasible region.
_BOUNDARY_MARGIN = 1e-9
# ruckig 0.19 throws on inputs exactly on a profile boundary, e.g. a rest-to-rest move of exactly
# 2 amax^3 / jmax^2 (rv6sl J1: 20 degrees, reached by four 5-degree policy steps). A retry with the
# jerk limit lowered by this relative amount plans normally and stays within the limits.
_JERK_NUDGE = 1e-9


@dataclass(frozen=True)
class Setpoint:
    """One streamed setpoint: positions [rad], velocities [rad/s], accelerations [rad/s²]."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


class _Mode(enum.Enum):
    HOLD = "hold"  # at rest, repeating the held position
    GOAL = "goal"  # position interface towards the goal
    BRAKE = "brake"  # velocity interface towards v = 0


class JointSmoother:
    """Online jerk-limited trajectory generator for n joints (ruckig).

    All arrays have one entry per joint: `max_velocity` [rad/s], `max_acceleration`
    [rad/s²], `max_jerk` [rad/s³], `lower`/`upper` position limits [rad]. `dt_s` is the
    control period [s]. Raises ValueError for mismatched shapes or non-positive limits.
    """

    def __init__(
        self,
        dt_s: float,
        max_velocity: np.ndarray,
        max_acceleration: np.ndarray,
        max_jerk: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
    ) -> None:
        arrays = {
            "max_velocity": max_velocity,
            "max_acceleration": max_acceleration,
            "max_jerk": max_jerk,
            "lower": lower,
            "upper": upper,
        }
        arrays = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in arrays.items()}
        n = arrays["lower"].size
        for key, values in arrays.items():
            if values.size != n or not np.all(np.isfinite(values)):
                raise ValueError(f"JointSmoother: {key} must be {n} finite values, got {values.tolist()}")
        for key in ("max_velocity", "max_acceleration", "max_jerk"):
            if np.any(arrays[key] <= 0):
                raise ValueError(f"JointSmoother: {key} must be positive, got {arrays[key].tolist()}")
        if np.any(arrays["lower"] >= arrays["upper"]):
            raise ValueError("JointSmoother: every lower limit must be below its upper limit")
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"JointSmoother: dt_s must be a positive period in seconds, got {dt_s}")
        self.n_joints = n
        self.dt_s = float(dt_s)
        self.max_velocity = arrays["max_velocity"]
        self.max_acceleration = arrays["max_acceleration"]
        self.max_jerk = arrays["max_jerk"]
        self.lower = arrays["lower"]
        self.upper = arrays["upper"]
        self.limit_hits = 0
        """How many times a setpoint had to be clamped at a position limit (see module doc)."""
        self._otg = Ruckig(n, self.dt_s)
        self._inp = InputParameter(n)
        self._out = OutputParameter(n)
        self._inp.max_velocity = self.max_velocity.tolist()
        self._inp.max_acceleration = self.max_acceleration.tolist()
        self._inp.max_jerk = self.max_jerk.tolist()
        self._mode = _Mode.HOLD
        self._replan = False
        self._goal = np.zeros(n)
        self.reset(np.clip(np.zeros(n), self.lower, self.upper))

    # ------------------------------------------------------------------ commands
    @property
    def done(self) -> bool:
        """True when at rest: the goal was reached or the brake finished."""
        return self._mode is _Mode.HOLD

    @property
    def goal(self) -> np.ndarray:
        """The current (clamped) goal [rad]; after a brake, the position it came to rest at."""
        return self._goal.copy()

    @property
    def state(self) -> Setpoint:
        """The last streamed setpoint (the state the next step continues from)."""
        return Setpoint(
            self._clipped(self._inp.current_position),
            np.array(self._inp.current_velocity),
            np.array(self._inp.current_acceleration),
        )

    def reset(
        self,
        position: np.ndarray,
        velocity: np.ndarray | None = None,
        acceleration: np.ndarray | None = None,
    ) -> None:
        """Start from a measured state: positions [rad], velocities [rad/s], accelerations [rad/s²].

        Velocity and acceleration default to zero and are clipped to the limits (they are
        estimates); an acceleration that would carry |v| past max_velocity is reduced. A moving
        start state brakes to rest. Raises InvalidCommandError for a wrong shape, non-finite
        values or a position outside [lower, upper].
        """
        p = self._vector(position, "position")
        if np.any(p < self.lower) or np.any(p > self.upper):
            bad = np.flatnonzero((p < self.lower) | (p > self.upper)).tolist()
            raise InvalidCommandError(
                f"start position outside the joint limits at joints {bad}: {p[bad].tolist()} rad "
                f"(limits {self.lower[bad].tolist()} .. {self.upper[bad].tolist()}); "
                "move the arm inside its limits first"
            )
        v = np.zeros(self.n_joints) if velocity is None else self._vector(velocity, "velocity")
        a = np.zeros(self.n_joints) if acceleration is None else self._vector(acceleration, "acceleration")
        v = np.clip(v, -self.max_velocity, self.max_velocity)
        a = np.clip(a, -self.max_acceleration, self.max_acceleration)
        # Ramping a to zero at max jerk changes v by sign(a) a²/(2 jmax): limit |a| so the speed
        # reached meanwhile stays within max_velocity, strictly inside (ruckig finds no profile
        # for a state exactly on that boundary).
        v_room = self.max_velocity * (1.0 - _BOUNDARY_MARGIN) - np.sign(a) * v
        a_room = np.sqrt(2.0 * self.max_jerk * np.maximum(v_room, 0.0))
        a = np.clip(a, -a_room, a_room)
        self._inp.current_position = p.tolist()
        self._inp.current_velocity = v.tolist()
        self._inp.current_acceleration = a.tolist()
        self._goal = p.copy()
        if np.any(v != 0.0) or np.any(a != 0.0):
            self.brake()
        else:
            self._mode = _Mode.HOLD

    def set_goal(self, position: np.ndarray) -> np.ndarray:
        """Plan towards a new goal [rad] from the current streamed state; returns the clamped goal.

        Raises InvalidCommandError for a wrong shape or non-finite values.
        """
        goal = np.clip(self._vector(position, "goal"), self.lower, self.upper)
        self._goal = goal
        self._inp.control_interface = ControlInterface.Position
        self._inp.target_position = goal.tolist()
        self._inp.target_velocity = [0.0] * self.n_joints
        self._inp.target_acceleration = [0.0] * self.n_joints
        self._mode = _Mode.GOAL
        self._replan = True
        return goal.copy()

    def brake(self) -> None:
        """Decelerate to rest (velocity interface, target velocity 0), then hold."""
        at_rest = not (np.any(self._inp.current_velocity) or np.any(self._inp.current_acceleration))
        if self._mode is _Mode.HOLD and at_rest:
            return
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.target_velocity = [0.0] * self.n_joints
        self._inp.target_acceleration = [0.0] * self.n_joints
        self._mode = _Mode.BRAKE
        self._replan = True

    def step(self) -> Setpoint:
        """Advance one control period and return the new setpoint.

        Raises HalError if ruckig rejects the input (should not happen with valid limits).
        """
        if self._mode is _Mode.HOLD:
            return Setpoint(self._clipped(self._inp.current_position), np.zeros(self.n_joints), np.zeros(self.n_joints))
        if self._replan:
            self._choose_plan()
            self._replan = False
        result = self._update()
        p = np.array(self._out.new_position)
        v = np.array(self._out.new_velocity)
        a = np.array(self._out.new_acceleration)
        if result is Result.Finished:
            if self._mode is _Mode.GOAL:
                p = self._goal.copy()
            v[:] = 0.0
            a[:] = 0.0
            self._goal = self._clipped(p)
            self._mode = _Mode.HOLD
        elif not self._hit_limit(p):
            # Hand ruckig its own state back unchanged: any change (even a rounding-level clip)
            # makes it re-plan silently, bypassing the limit check of _choose_plan().
            self._out.pass_to_input(self._inp)
            return Setpoint(self._clipped(p), v, a)
        p, v, a = self._stop_at_limits(p, v, a)
        self._inp.current_position = p.tolist()
        self._inp.current_velocity = v.tolist()
        self._inp.current_acceleration = a.tolist()
        return Setpoint(self._clipped(p), v, a)

    # ------------------------------------------------------------------ internals
    def _vector(self, values: np.ndarray, what: str) -> np.ndarray:
        try:
            x = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidCommandError(f"{what} must be {self.n_joints} numbers, got {values!r}") from exc
        if x.shape != (self.n_joints,):
            raise InvalidCommandError(f"{what} must have shape ({self.n_joints},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InvalidCommandError(f"{what} has NaN/inf at joints {np.flatnonzero(~np.isfinite(x)).tolist()}")
        return x

    def _jerk_limits(self, current_first: bool) -> tuple[list[float], list[float]]:
        """The jerk limits to try: the configured ones and those nudged below them (_JERK_NUDGE).

        current_first: the ones ruckig's input holds now first. `_update` keeps the limit the plan
        was made with: switching would make ruckig re-plan silently mid-move, bypassing the
        position-limit check of `_choose_plan`.
        """
        configured, nudged = self.max_jerk.tolist(), (self.max_jerk * (1.0 - _JERK_NUDGE)).tolist()
        if current_first and list(self._inp.max_jerk) == nudged:
            return nudged, configured
        return configured, nudged

    def _update(self) -> Result:
        """One ruckig update; a numerically degenerate plan is retried with a nudged jerk limit, then
        without time synchronisation."""
        for synchronization in (self._inp.synchronization, Synchronization.No):
            for jerk in self._jerk_limits(current_first=True):
                self._inp.synchronization = synchronization
                self._inp.max_jerk = jerk
                try:
                    result = self._otg.update(self._inp, self._out)
                except RuckigError:
                    continue
                if result in (Result.Working, Result.Finished):
                    return result
        raise HalError(f"ruckig could not plan the motion from this state; input: {self._inp}")

    def _plan_stays_inside(self) -> tuple[bool, Trajectory | None]:
        """Plan from the current input; (whether its positions stay inside the limits, the plan or None)."""
        traj, result = Trajectory(self.n_joints), None
        for jerk in self._jerk_limits(current_first=False):
            self._inp.max_jerk = jerk
            try:
                result = self._otg.calculate(self._inp, traj)
            except RuckigError:
                continue
            break
        if result not in (Result.Working, Result.Finished):
            return False, None
        lo = np.array([e.min for e in traj.position_extrema])
        hi = np.array([e.max for e in traj.position_extrema])
        inside = bool(np.all(lo >= self.lower - _PLAN_SLACK_RAD) and np.all(hi <= self.upper + _PLAN_SLACK_RAD))
        return inside, traj

    def _choose_plan(self) -> None:
        """Pick the first candidate plan whose positions stay inside the limits (see module doc)."""
        self._inp.synchronization = Synchronization.Time
        inside, traj = self._plan_stays_inside()
        if inside:
            return
        if self._mode is _Mode.BRAKE:
            # Stop at the nearest reachable rest position inside the limits instead.
            ends = np.array(self._inp.current_position) if traj is None else np.array(traj.at_time(traj.duration)[0])
            rest = np.clip(ends, self.lower, self.upper)
            self._inp.control_interface = ControlInterface.Position
            self._inp.target_position = rest.tolist()
        self._inp.synchronization = Synchronization.No
        inside, _ = self._plan_stays_inside()
        if not inside:
            log.warning(
                "no jerk-limited plan keeps the joints inside their limits from this state; "
                "setpoints will be clamped at the limit"
            )

    def _clipped(self, p) -> np.ndarray:
        """Positions clipped into the limits (removes ruckig's rounding-level excursions)."""
        return np.clip(np.asarray(p, dtype=np.float64), self.lower, self.upper)

    def _hit_limit(self, p: np.ndarray) -> bool:
        return bool(np.any(self._out_of_limits(p)))

    def _out_of_limits(self, p: np.ndarray) -> np.ndarray:
        """Per joint: whether a streamed position passed a limit by more than _STREAM_SLACK_RAD."""
        return (p < self.lower - _STREAM_SLACK_RAD) | (p > self.upper + _STREAM_SLACK_RAD)

    def _stop_at_limits(
        self, p: np.ndarray, v: np.ndarray, a: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hard-stop joints that passed a limit (v = a = 0 there), report it, and re-plan."""
        out = self._out_of_limits(p)
        if not np.any(out):
            return p, v, a
        joints = np.flatnonzero(out).tolist()
        self.limit_hits += 1
        log.warning(
            "setpoint clamped at the position limit on joints %s (%s rad, limits %s .. %s): "
            "the state could not be brought to rest inside the limits",
            joints,
            p[joints].tolist(),
            self.lower[joints].tolist(),
            self.upper[joints].tolist(),
        )
        p = self._clipped(p)
        v, a = v.copy(), a.copy()
        v[out] = 0.0
        a[out] = 0.0
        self._replan = True
        return p, v, a
