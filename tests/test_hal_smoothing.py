"""Property tests: every setpoint the ruckig smoother streams respects the robot's limits."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hal.errors import InvalidCommandError
from hal.smoothing import JointSmoother

# Float error only: ruckig integrates exactly, so the bounds hold up to rounding.
RTOL = 1e-6
ATOL = 1e-9
MAX_STEPS = 20_000


@dataclass
class Limits:
    dt_s: float
    lower: np.ndarray
    upper: np.ndarray
    vmax: np.ndarray
    amax: np.ndarray
    jmax: np.ndarray

    def smoother(self) -> JointSmoother:
        return JointSmoother(self.dt_s, self.vmax, self.amax, self.jmax, self.lower, self.upper)


def _arrays(n: int, lo: float, hi: float) -> st.SearchStrategy[np.ndarray]:
    return st.lists(st.floats(lo, hi), min_size=n, max_size=n).map(np.array)


@st.composite
def limits(draw: st.DrawFn) -> Limits:
    n = draw(st.integers(1, 3))
    lower = draw(_arrays(n, -3.0, 0.0))
    span = draw(_arrays(n, 0.2, 4.0))
    return Limits(
        dt_s=draw(st.sampled_from([0.004, 0.01])),
        lower=lower,
        upper=lower + span,
        vmax=draw(_arrays(n, 0.5, 5.0)),
        amax=draw(_arrays(n, 1.0, 20.0)),
        jmax=draw(_arrays(n, 5.0, 300.0)),
    )


# A goal as a fraction of each joint's range: 0 and 1 sit on the limits, outside [0, 1] is clamped.
fractions = st.one_of(st.sampled_from([-0.3, 0.0, 1.0, 1.3]), st.floats(-0.2, 1.2))
events = st.lists(
    st.tuples(
        st.sampled_from(["goal", "goal", "brake"]),
        st.lists(fractions, min_size=3, max_size=3),
        st.integers(1, 250),  # control periods before the next event (re-plans mid-motion)
    ),
    min_size=1,
    max_size=4,
)


class Recorder:
    """Records the streamed setpoints, then checks them all at once against the limits and each against its
    predecessor (a property test streams ~10^5 setpoints: checked one by one, the checks cost more than the
    smoother)."""

    def __init__(self, lim: Limits, start: np.ndarray, v0: np.ndarray, a0: np.ndarray) -> None:
        self.lim = lim
        self._rows = [(start.copy(), v0.copy(), a0.copy())]

    def check(self, sp) -> None:
        self._rows.append((sp.position, sp.velocity, sp.acceleration))

    def _stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p, v, a = (np.array(column) for column in zip(*self._rows, strict=True))
        return p, v, a

    def assert_inside_limits(self) -> None:
        """Every streamed position inside the joint limits, |v| and |a| within theirs (the first bad one shown)."""
        lim, (p, v, a) = self.lim, self._stacked()
        caps = ((p >= lim.lower) & (p <= lim.upper), np.abs(v) <= lim.vmax * (1 + RTOL) + ATOL,
                np.abs(a) <= lim.amax * (1 + RTOL) + ATOL)
        for name, values, ok in zip(("position", "velocity", "acceleration"), (p, v, a), caps, strict=True):
            bad = np.flatnonzero(~ok[1:].all(axis=1))  # row 0 is the start, not a streamed setpoint
            assert bad.size == 0, f"setpoint {bad[0] + 1}: {name} {values[bad[0] + 1]} outside its limits"

    @property
    def continuity_violations(self) -> int:
        """Setpoints whose finite differences to the one before exceed the v, a or j limits (a clamp at a
        limit breaks it)."""
        lim, (p, v, a) = self.lim, self._stacked()
        dt = lim.dt_s
        ok = ((np.abs(np.diff(p, axis=0)) / dt <= lim.vmax * (1 + RTOL) + ATOL)
              & (np.abs(np.diff(v, axis=0)) / dt <= lim.amax * (1 + RTOL) + ATOL)
              & (np.abs(np.diff(a, axis=0)) / dt <= lim.jmax * (1 + RTOL) + ATOL))
        return int((~ok.all(axis=1)).sum())


def _run_until_done(sm: JointSmoother, rec: Recorder) -> None:
    """Step until the smoother rests; every setpoint streamed into `rec` is then checked against the limits."""
    for _ in range(MAX_STEPS):
        if sm.done:
            rec.assert_inside_limits()
            return
        rec.check(sm.step())
    pytest.fail(f"smoother did not come to rest within {MAX_STEPS} periods")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lim=limits(), start_frac=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3), evs=events)
# found by CI: a stop exactly at the lower limit streamed -1.8e-9 rad, which was hard-stopped (a jerk jump)
@example(lim=Limits(dt_s=0.004, lower=np.array([0.0, 0.0]), upper=np.array([1.0, 0.5]), vmax=np.array([1.0, 1.0]),
                    amax=np.array([1.0, 3.0]), jmax=np.array([5.0, 27.0])),
         start_frac=[0.0, 0.5, 0.0],
         evs=[("goal", [1.0, -0.3, -0.3], 7), ("brake", [-0.3, -0.3, -0.3], 1), ("goal", [-0.3, -0.3, -0.3], 1)])
def test_streamed_setpoints_respect_all_limits_and_reach_the_goal(lim, start_frac, evs):
    n = lim.lower.size
    span = lim.upper - lim.lower
    start = lim.lower + np.array(start_frac[:n]) * span
    sm = lim.smoother()
    sm.reset(start)
    rec = Recorder(lim, start, np.zeros(n), np.zeros(n))
    for kind, frac, steps in evs:
        if kind == "goal":
            goal = sm.set_goal(lim.lower + np.array(frac[:n]) * span)
            assert np.all(goal >= lim.lower) and np.all(goal <= lim.upper)
        else:
            sm.brake()
        for _ in range(steps):
            rec.check(sm.step())
    _run_until_done(sm, rec)
    assert rec.continuity_violations == 0
    assert sm.limit_hits == 0, "a plan from a state the smoother produced itself must not need clamping"
    final = sm.step()
    np.testing.assert_array_equal(final.velocity, 0.0)
    np.testing.assert_array_equal(final.acceleration, 0.0)
    if evs[-1][0] == "goal":
        np.testing.assert_allclose(final.position, sm.goal, rtol=0, atol=1e-9)
        expected = np.clip(lim.lower + np.array(evs[-1][1][:n]) * span, lim.lower, lim.upper)
        np.testing.assert_allclose(sm.goal, expected, rtol=0, atol=1e-12)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lim=limits(),
    start_frac=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3),
    v_frac=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    a_frac=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    brake_first=st.booleans(),
)
def test_a_moving_measured_start_never_leaves_the_limits(lim, start_frac, v_frac, a_frac, brake_first):
    n = lim.lower.size
    start = lim.lower + np.array(start_frac[:n]) * (lim.upper - lim.lower)
    v0, a0 = np.array(v_frac[:n]) * lim.vmax, np.array(a_frac[:n]) * lim.amax
    sm = lim.smoother()
    sm.reset(start, v0, a0)
    if not brake_first:
        sm.set_goal(lim.lower + 0.5 * (lim.upper - lim.lower))
    # reset() may reduce an acceleration estimate that would overshoot vmax; continue from its state.
    s0 = sm.state
    np.testing.assert_array_equal(s0.position, start)
    assert np.all(np.abs(s0.acceleration) <= np.abs(a0))
    rec = Recorder(lim, s0.position, s0.velocity, s0.acceleration)
    _run_until_done(sm, rec)  # every setpoint's position, |v| and |a| are checked
    if sm.limit_hits == 0:
        assert rec.continuity_violations == 0


def test_a_start_moving_out_of_a_limit_is_clamped_and_reported(caplog):
    lim = Limits(0.004, np.array([-1.0]), np.array([1.0]), np.array([2.0]), np.array([4.0]), np.array([40.0]))
    sm = lim.smoother()
    sm.reset(np.array([0.999]), velocity=np.array([2.0]))
    rec = Recorder(lim, np.array([0.999]), np.array([2.0]), np.zeros(1))
    with caplog.at_level(logging.WARNING, logger="hal.smoothing"):
        _run_until_done(sm, rec)
    assert sm.limit_hits >= 1
    assert "clamped at the position limit" in caplog.text
    assert sm.state.position[0] <= 1.0


def test_brake_mid_motion_stops_short_of_the_goal():
    lim = Limits(0.004, np.array([-3.0]), np.array([3.0]), np.array([1.0]), np.array([4.0]), np.array([40.0]))
    sm = lim.smoother()
    sm.reset(np.array([0.0]))
    sm.set_goal(np.array([2.5]))
    for _ in range(250):  # 1 s: cruising at full speed
        sm.step()
    assert sm.state.velocity[0] == pytest.approx(1.0)
    sm.brake()
    rec = Recorder(lim, sm.state.position, sm.state.velocity, sm.state.acceleration)
    _run_until_done(sm, rec)
    assert 1.0 < sm.state.position[0] < 2.0
    assert rec.continuity_violations == 0


def test_reset_refuses_a_start_outside_the_limits():
    lim = Limits(0.004, np.array([-1.0]), np.array([1.0]), np.array([1.0]), np.array([4.0]), np.array([40.0]))
    with pytest.raises(InvalidCommandError, match="outside the joint limits"):
        lim.smoother().reset(np.array([1.5]))


@pytest.mark.parametrize("bad", [[np.nan], [np.inf], [0.1, 0.2]])
def test_set_goal_refuses_non_finite_or_misshapen_goals(bad):
    lim = Limits(0.004, np.array([-1.0]), np.array([1.0]), np.array([1.0]), np.array([4.0]), np.array([40.0]))
    sm = lim.smoother()
    sm.reset(np.array([0.0]))
    with pytest.raises(InvalidCommandError):
        sm.set_goal(np.array(bad))
    assert sm.done


def test_a_move_exactly_on_a_ruckig_profile_boundary_still_reaches_its_goal() -> None:
    # rv6sl J1 at 20 deg (four 5-degree steps, summed in floating point) back to home: the distance is
    # exactly 2 amax^3 / jmax^2, where ruckig 0.19 throws; this faulted the mock CAN arm mid-experiment
    from robots.catalogue import get_robot

    desc = get_robot("rv6sl")
    smoother = JointSmoother(1 / 250, desc.max_velocity, desc.max_acceleration, desc.max_jerk, desc.lower, desc.upper)
    start = desc.home.copy()
    start[:3] = [0.3490658503988661, 0.3316125578789222, 1.850049007113989]
    smoother.reset(start)
    smoother.set_goal(desc.home)
    for step in range(1000):
        setpoint = smoother.step()
        assert np.all(np.abs(setpoint.acceleration) <= desc.max_acceleration * (1 + 1e-6))
        # one plan for the whole move: a silent re-plan would skip the position-limit check
        assert step == 0 or not smoother._out.new_calculation
        if smoother.done:
            break
    np.testing.assert_allclose(setpoint.position, desc.home, atol=1e-9)
