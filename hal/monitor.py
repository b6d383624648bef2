"""`MotionMonitor`: the front's check of the measured pose against the limits and the setpoints.

Every control period the front hands it the measured joint positions (with the time each joint's
sample was taken) before the next setpoint goes out. Three checks, each one a fault that stops
the arm (the front calls `fault()`), none of them trusting the backend's own reports:

- limits: a measured position more than `limit_margin_rad` outside the joint limits. The margin
  covers what a drive may overshoot and quantise; the setpoints themselves never leave the limits.
- following error (as CiA 402's following-error window, objects 0x6065/0x6066): the measured
  sample is compared with the setpoints commanded in the `Tracking.lag_s` (+ one period) before
  the sample was taken, i.e. with what the drive can have been following at that moment; a
  distance beyond `following_window_rad` from all of them is a fault. Comparing by sample time
  keeps late feedback (a stalled thread, a delayed frame) from reading as a following error.
- impossible jump: between two samples a joint cannot move further than its setpoints moved
  plus `jump_velocity_factor` x its velocity limit x the time between the samples, plus
  `jump_slack_rad` (a re-zeroed encoder, a spliced-in reading).

Backends declare how they move (`Tracking`): a teleporting or ideal backend reaches a setpoint
within the period (lag 0), a drive behind a bus trails it by its feedback latency and tracking
lag. At enable() a pose just outside the limits is allowed (the front starts it clipped): the
allowances start wide enough to hold that pose and only shrink as the joint comes back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hal.errors import ArmConfigError


@dataclass(frozen=True)
class MonitorConfig:
    """Windows of the motion monitor (joint side).

    enabled: run the checks (switch off only for a bench that injects faults on purpose).
    limit_margin_rad: how far outside a joint limit a measured position may be [rad].
    following_window_rad: how far a measured position may be from the setpoints it follows [rad].
    jump_velocity_factor: a joint's speed between samples may reach this x its velocity limit.
    jump_slack_rad: added to the jump bound (quantisation, noise) [rad].
    """

    enabled: bool = True
    limit_margin_rad: float = 0.02
    following_window_rad: float = 0.03
    jump_velocity_factor: float = 1.5
    jump_slack_rad: float = 0.03

    def __post_init__(self) -> None:
        for key in ("limit_margin_rad", "following_window_rad", "jump_velocity_factor", "jump_slack_rad"):
            value = getattr(self, key)
            if isinstance(value, bool) or not (isinstance(value, int | float) and math.isfinite(value)
                                               and value > 0):
                raise ArmConfigError(f"MonitorConfig.{key} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class Tracking:
    """How a backend's measured pose follows its setpoints.

    lag_s: how long after a setpoint the measured position may still trail it (feedback latency +
        the drive's tracking lag) [s]; 0 for a backend that reaches each setpoint within the period.
    max_sample_age_s: how old a measured sample may be when read (the setpoint history the
        monitor keeps covers it) [s].
    """

    lag_s: float = 0.0
    max_sample_age_s: float = 0.0

    def __post_init__(self) -> None:
        for key in ("lag_s", "max_sample_age_s"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ArmConfigError(f"Tracking.{key} must be a non-negative number of seconds, got {value!r}")


class MotionMonitor:
    """The three checks over a ring of recent setpoints; not thread-safe (the front's lock guards it).

    names / lower / upper / max_velocity: per joint [rad, rad/s]; dt_s: the control period [s].
    """

    def __init__(self, names: tuple[str, ...], lower: np.ndarray, upper: np.ndarray, max_velocity: np.ndarray,
                 dt_s: float, tracking: Tracking, config: MonitorConfig) -> None:
        self.names = names
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)
        self.max_velocity = np.asarray(max_velocity, dtype=np.float64)
        self.dt_s = dt_s
        self.tracking = tracking
        self.config = config
        self.window_s = tracking.lag_s + dt_s  # setpoints this far before a sample can explain it
        n = len(names)
        size = math.ceil((self.window_s + tracking.max_sample_age_s) / dt_s) + 4
        self._times = np.full(size, -np.inf)
        self._setpoints = np.zeros((size, n))
        self._next = 0
        self._count = 0
        self._last_q: np.ndarray | None = None
        self._last_t: np.ndarray | None = None
        self._limit_allow = np.full(n, config.limit_margin_rad)
        self._follow_allow = np.full(n, config.following_window_rad)

    def reset(self, now_s: float, setpoint: np.ndarray, measured: np.ndarray, sample_times_s: np.ndarray) -> None:
        """Start over from `setpoint` (enable, resync); allowances widen to hold the measured pose."""
        self._count = 0
        self._next = 0
        self._times[:] = -np.inf
        self.record(now_s, setpoint)
        q = np.asarray(measured, dtype=np.float64)
        cfg = self.config
        outside = np.maximum(self.lower - q, 0.0) + np.maximum(q - self.upper, 0.0)
        self._limit_allow = cfg.limit_margin_rad + outside
        self._follow_allow = cfg.following_window_rad + np.abs(q - setpoint)
        self._last_q = q.copy()
        self._last_t = np.asarray(sample_times_s, dtype=np.float64).copy()

    def record(self, now_s: float, setpoint: np.ndarray) -> None:
        """A setpoint went out at `now_s` [s]."""
        self._times[self._next] = now_s
        self._setpoints[self._next] = setpoint
        self._next = (self._next + 1) % len(self._times)
        self._count = min(self._count + 1, len(self._times))

    def check(self, measured: np.ndarray, sample_times_s: np.ndarray) -> str | None:
        """The first violation as a message naming the joint and what to do, or None."""
        if not self.config.enabled or self._count == 0:
            return None
        q = np.asarray(measured, dtype=np.float64)
        ts = np.asarray(sample_times_s, dtype=np.float64)
        cfg = self.config
        outside = np.maximum(self.lower - q, 0.0) + np.maximum(q - self.upper, 0.0)
        bad = np.flatnonzero(outside > self._limit_allow)
        if bad.size:
            j = int(bad[0])
            return (f"motion monitor: joint '{self.names[j]}' measures {q[j]:.4f} rad, outside its limits "
                    f"[{self.lower[j]:.4f}, {self.upper[j]:.4f}] by more than {self._limit_allow[j]:.3f} rad; "
                    "check the drive and its feedback (encoder, zero offset, another master on the bus), "
                    "move the joint inside by hand, then reset_fault()")
        lo, hi, span = self._setpoint_ranges(ts)
        error = np.maximum(lo - q, 0.0) + np.maximum(q - hi, 0.0)
        bad = np.flatnonzero(error > self._follow_allow)
        if bad.size:
            j = int(bad[0])
            return (f"motion monitor: following error on joint '{self.names[j]}': measured {q[j]:.4f} rad, "
                    f"setpoints {lo[j]:.4f}..{hi[j]:.4f} rad in the {self.window_s * 1e3:.0f} ms before the "
                    f"sample, window {self._follow_allow[j]:.3f} rad; the drive is not following (blocked, "
                    "too weak, or moved by someone else): check it, then reset_fault()")
        if self._last_q is not None and self._last_t is not None:
            elapsed = np.maximum(ts - self._last_t, 0.0)
            elapsed = np.where(np.isfinite(elapsed), elapsed, 0.0)
            reach = cfg.jump_velocity_factor * self.max_velocity * elapsed + span + cfg.jump_slack_rad
            moved = np.abs(q - self._last_q)
            bad = np.flatnonzero(moved > reach)
            if bad.size:
                j = int(bad[0])
                return (f"motion monitor: joint '{self.names[j]}' jumped {moved[j]:.4f} rad "
                        f"({self._last_q[j]:.4f} -> {q[j]:.4f}) in {elapsed[j] * 1e3:.1f} ms, more than its "
                        f"velocity limit allows ({reach[j]:.4f} rad); its feedback cannot be trusted (re-zeroed "
                        "encoder, forged frames): check the drive, then reset_fault()")
        self._last_q, self._last_t = q.copy(), ts.copy()
        self._limit_allow = np.maximum(cfg.limit_margin_rad, np.minimum(self._limit_allow,
                                                                        outside + cfg.limit_margin_rad))
        self._follow_allow = np.maximum(cfg.following_window_rad, np.minimum(self._follow_allow,
                                                                             error + cfg.following_window_rad))
        return None

    def _setpoint_ranges(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per joint: min and max of the setpoints that can explain a sample at ts, and the span of the
        setpoints between the previous sample's window and this one (for the jump bound)."""
        order = (np.arange(self._count) + self._next - self._count) % len(self._times)
        times = self._times[order]
        sps = self._setpoints[order]
        n = sps.shape[1]
        lo, hi, span = np.empty(n), np.empty(n), np.zeros(n)
        prev = self._last_t if self._last_t is not None else ts
        for j in range(n):
            # the setpoint in force when the window opened, and every one sent until the sample
            first = max(int(np.searchsorted(times, ts[j] - self.window_s, side="right")) - 1, 0)
            last = max(int(np.searchsorted(times, ts[j], side="right")), first + 1)
            column = sps[first:last, j]
            lo[j], hi[j] = column.min(), column.max()
            start = max(int(np.searchsorted(times, min(prev[j], ts[j]) - self.window_s, side="right")) - 1, 0)
            moving = sps[start:last, j]
            span[j] = moving.max() - moving.min()
        return lo, hi, span
