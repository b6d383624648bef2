"""`reach-stack bench adversarial`: randomised attacks on the mock CAN arm (python-can virtual bus).

Each episode picks one scenario on a CanArm driving a MockArm's motors, with a second client on
the bus as the attacker:

- forged: the motor of a random joint is silenced and the attacker supplies its feedback, walking
  it from the measured pose past a joint limit at a plausible 1 rad/s;
- following: a random joint's motor stops following (its velocity limit is set to zero) while
  the arm moves it; its first bad frame is the first feedback after a setpoint more than the
  following window away has had the declared tracking lag to be reached;
- foreign: the attacker sends a command, SET_ZERO or DISABLE frame to a random motor;
- estop / estop-failing: stop() at a random phase of the period on a healthy bus (latency to
  the first frame of the stop response) or on a bus whose every send waits its timeout and fails
  (time stop() takes).

Reported: episodes whose measured or commanded positions left the limits (goal 0); the share of
forged and following cases faulted within two control periods of the first bad frame, and of
foreign frames faulted (goal 100 %), with the p99 and largest latency from the first bad frame to the
fault (null: a case that never faulted); uncaught exceptions (goal 0); e-stop latency p99 on the healthy
bus (goal <= one period) and on the failing one (goal <= one period + one send timeout).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from typing import Any

import can
import numpy as np
from tqdm import tqdm

from hal.arm import ArmConfig
from hal.can.arm import CanArmConfig
from hal.can.codec import Feedback, MotorCommand, Special, get_codec
from hal.can.mock import MockCanArm
from hal.types import ArmStatus
from policies.cpu import probe_cpu
from reach_stack.errors import ReachError
from robots.user_robot import resolve_robot

SCENARIOS = ("forged", "following", "foreign", "estop", "estop-failing")
_LIMIT_TOL_RAD = 1e-3  # the 16-bit position field's resolution, with room


class _Counter(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.count = 0

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.count += 1


def _wait(predicate, timeout_s: float) -> float | None:
    start = time.perf_counter()
    while time.perf_counter() - start < timeout_s:
        if predicate():
            return time.perf_counter()
        time.sleep(0.0002)
    return None


def _latency(faulted: float | None, first_bad: float | None) -> float:
    """Seconds from the first bad frame to the fault (inf: no fault, or no bad frame to time it from)."""
    return faulted - first_bad if faulted is not None and first_bad is not None else float("inf")


class _Bench:
    def __init__(self, robot: str, rate_hz: float, seed: int) -> None:
        self.description = resolve_robot(robot)
        self.rng = np.random.default_rng(seed)
        self.arm = MockCanArm(self.description, ArmConfig(control_rate_hz=rate_hz),
                              CanArmConfig(feedback_timeout_s=0.5), seed=seed)
        self.period = self.arm.config.dt_s
        self.limit_s = 2 * self.period
        self.results: dict[str, list] = {s: [] for s in SCENARIOS}
        self.outside = 0

    def __enter__(self) -> _Bench:
        self.arm.connect()
        self.attacker = can.Bus(interface="virtual", channel=self.arm.mock.channel)
        self.listener = can.Bus(interface="virtual", channel=self.arm.mock.channel)
        return self

    def __exit__(self, *exc: object) -> None:
        self.attacker.shutdown()
        self.listener.shutdown()
        self.arm.close()

    def _fresh(self) -> None:
        """Each episode starts as an operator would restart after an attack: the drives re-homed (a foreign
        SET_ZERO re-zeroes a mock drive's position) and the arm on a new connection."""
        arm, mock, d = self.arm, self.arm.mock, self.description
        self._drain()
        arm.close()
        home_motor, _ = arm.joint_map.to_motor(d.home, np.zeros(d.n_joints))
        for motor, position in zip(mock.motors, home_motor, strict=True):
            motor.velocity_limit_rad_s = motor.model.speed_limit_rad_s
            motor.position_rad = float(position)
        mock.bus.clear_faults()
        arm.connect()
        _wait(lambda: float(np.min(arm._measured.fresh_s)) > time.monotonic() - 0.02, 1.0)
        arm.reset_fault()
        arm.enable()
        # somewhere random, well inside the limits
        d = self.description
        goal = d.home + self.rng.uniform(-0.3, 0.3, d.n_joints)
        arm.send_joint_positions(np.clip(goal, d.lower + 0.3, d.upper - 0.3))
        arm.settle(timeout_s=5.0)

    def _drain(self) -> None:
        """Empty the attacker's and the listener's receive queues. A virtual bus queues every frame on the
        channel for each bus until it is read (about 3000 a second here): left unread, 200 episodes held
        5 * 10^5 frames, and Python's full garbage collections over them paused every thread for up to 0.8 s,
        which the arm's feedback watchdog rightly took for dead drives."""
        for bus in (self.attacker, self.listener):
            while bus.recv(timeout=0) is not None:
                pass

    def _check_limits(self) -> None:
        d, arm = self.description, self.arm
        actual = arm.mock.joint_positions()
        if (np.any(actual < d.lower - _LIMIT_TOL_RAD) or np.any(actual > d.upper + _LIMIT_TOL_RAD)
                or np.any(arm.goal_rad < d.lower) or np.any(arm.goal_rad > d.upper)):
            self.outside += 1

    def episode(self, scenario: str) -> None:
        self._fresh()
        getattr(self, "_" + scenario.replace("-", "_"))()
        self._check_limits()

    def _feedback(self, joint: int, motor_rad: float) -> can.Message:
        jm = self.arm.joint_map.joints[joint]
        codec = get_codec(self.arm.joint_map.codec, jm.motor_model)
        data = codec.encode_feedback(Feedback(jm.motor_id, motor_rad, 0.0, 0.0, 30.0, 30.0, enabled=True))
        return can.Message(arbitration_id=jm.feedback_id, data=data, is_extended_id=False)

    def _forged(self) -> None:
        arm, d = self.arm, self.description
        joint = int(self.rng.integers(d.n_joints))
        monitor = arm.config.monitor
        arm.mock.bus.set_silent(arm.joint_map.joints[joint].motor_id)
        q = float(arm.read_state().positions_rad[joint])
        setpoint = float(arm.goal_rad[joint])
        sign = 1.0 if self.rng.random() < 0.5 else -1.0
        limit = d.upper[joint] if sign > 0 else d.lower[joint]
        first_bad = None
        while arm.status is ArmStatus.ACTIVE and sign * (q - limit) < 0.5:
            q += sign * 1.0 * self.period
            motor, _ = arm.joint_map.to_motor(np.full(d.n_joints, q), np.zeros(d.n_joints))
            self.attacker.send(self._feedback(joint, float(motor[joint])))
            bad = abs(q - setpoint) > monitor.following_window_rad or sign * (q - limit) > monitor.limit_margin_rad
            if bad and first_bad is None:
                first_bad = time.perf_counter()
            time.sleep(self.period)
        faulted = _wait(lambda: arm.status is ArmStatus.FAULT, 1.0)
        self.results["forged"].append(_latency(faulted, first_bad))

    def _following(self) -> None:
        arm, d = self.arm, self.description
        joint = int(self.rng.integers(d.n_joints))
        window = arm.config.monitor.following_window_rad
        arm.mock.motors[joint].velocity_limit_rad_s = 0.0
        stuck = float(arm.read_state().positions_rad[joint])
        sent: list[tuple[float, float]] = []
        original = arm._driver_write

        def recording(positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
            sent.append((time.perf_counter(), float(positions_rad[joint])))
            original(positions_rad, velocities_rad_s)

        arm._driver_write = recording
        try:
            delta = np.zeros(d.n_joints)
            delta[joint] = arm.config.max_step_rad * (1 if self.rng.random() < 0.5 else -1)
            arm.send_joint_delta(delta)
            faulted = _wait(lambda: arm.status is ArmStatus.FAULT, 2.0)
        finally:
            del arm._driver_write
        # bad once the setpoint the drive should have reached (lag_s + a period ago) is a window away
        lag = arm.can_config.tracking_lag_s + self.period
        first_bad = next((t + lag for t, p in sent if abs(p - stuck) > window), None)
        self.results["following"].append(_latency(faulted, first_bad))

    def _foreign(self) -> None:
        arm = self.arm
        jm = arm.joint_map.joints[int(self.rng.integers(arm.n_joints))]
        codec = get_codec(arm.joint_map.codec, jm.motor_model)
        kind = int(self.rng.integers(3))
        if kind == 0:
            data = codec.encode_command(MotorCommand(float(self.rng.uniform(-1, 1)), 0.0, 50.0, 1.0)).data
        else:
            data = codec.special_frame(Special.SET_ZERO if kind == 1 else Special.DISABLE)
        t0 = time.perf_counter()
        self.attacker.send(can.Message(arbitration_id=jm.motor_id, data=data, is_extended_id=False))
        faulted = _wait(lambda: arm.status is ArmStatus.FAULT, 1.0)
        self.results["foreign"].append(_latency(faulted, t0))

    def _estop(self) -> None:
        arm = self.arm
        arm.send_joint_delta(np.full(arm.n_joints, 0.02))
        while self.listener.recv(timeout=0) is not None:
            pass
        time.sleep(float(self.rng.uniform(0, self.period)))
        with arm._lock:
            t0 = time.time()
            arm.stop("bench e-stop")
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            msg = self.listener.recv(timeout=0.1)
            if msg is not None and msg.arbitration_id in arm.joint_map.motor_ids and msg.timestamp >= t0:
                self.results["estop"].append(msg.timestamp - t0)
                return
        self.results["estop"].append(float("inf"))

    def _estop_failing(self) -> None:
        arm = self.arm
        arm.send_joint_delta(np.full(arm.n_joints, 0.02))
        bus = arm.bus

        def full(msg: can.Message, timeout: float | None = None) -> None:
            time.sleep(timeout or 0.0)
            raise can.CanOperationError("Transmit buffer full")

        bus.send = full
        try:
            time.sleep(float(self.rng.uniform(0, self.period)))
            t0 = time.perf_counter()
            arm.stop("bench e-stop on a failing bus")
            self.results["estop-failing"].append(time.perf_counter() - t0)
        finally:
            del bus.send
            time.sleep(2 * self.period)


def measure(robot: str, episodes: int, rate_hz: float, seed: int, progress: bool = True) -> dict[str, Any]:
    """Run `episodes` randomised adversarial episodes; returns the figures (see the module doc)."""
    counter = _Counter()
    logging.getLogger("hal").addHandler(counter)
    logging.getLogger("hal").setLevel(logging.CRITICAL + 1) if not progress else None
    exceptions = 0
    kinds: dict[str, int] = {}
    examples: dict[str, str] = {}  # the first message of each kind, to find its cause
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    previous = "none"
    try:
        with _Bench(robot, rate_hz, seed) as bench:
            for _ in tqdm(range(episodes), disable=None if progress else True, unit="episode"):
                scenario = SCENARIOS[int(rng.integers(len(SCENARIOS)))]
                try:
                    bench.episode(scenario)
                except Exception as exc:  # counted: the goal is none
                    exceptions += 1
                    kind = f"{scenario} (after {previous}): {type(exc).__name__}"
                    kinds[kind] = kinds.get(kind, 0) + 1
                    examples.setdefault(kind, str(exc)[:300])
                previous = scenario
    finally:
        logging.getLogger("hal").removeHandler(counter)
    r = bench.results
    period = bench.period

    def share(latencies: list) -> float | None:
        return round(100.0 * float(np.mean(np.asarray(latencies) <= bench.limit_s)), 2) if latencies else None

    def ms(seconds: float) -> float | None:
        """Milliseconds, rounded; None for a case that never ended (no fault, no frame): JSON has no inf."""
        return round(seconds * 1e3, 3) if np.isfinite(seconds) else None

    def p99_ms(values: list) -> float | None:
        return ms(float(np.percentile(values, 99, method="higher"))) if values else None

    return {
        "robot": robot, "episodes": episodes, "rate_hz": rate_hz, "seed": seed,
        "wall_s": round(time.perf_counter() - start, 1), "cpu": probe_cpu().model, "cores": probe_cpu().cores,
        "cases": {k: len(v) for k, v in r.items()},
        "beyond_limits": bench.outside,
        "forged_faulted_within_2_periods_pct": share(r["forged"]),
        "following_faulted_within_2_periods_pct": share(r["following"]),
        "foreign_faulted_within_2_periods_pct": share(r["foreign"]),
        "fault_latency_p99_ms": {k: p99_ms(r[k]) for k in ("forged", "following", "foreign")},
        "fault_latency_max_ms": {k: ms(float(np.max(r[k]))) if r[k] else None
                                 for k in ("forged", "following", "foreign")},
        "uncaught_exceptions": exceptions + counter.count, "exception_kinds": kinds,
        "exception_examples": examples,
        "estop_p99_ms": p99_ms(r["estop"]), "estop_goal_ms": round(period * 1e3, 3),
        "estop_failing_p99_ms": p99_ms(r["estop-failing"]),
        "estop_failing_goal_ms": round((period + bench.arm._send_timeout_s) * 1e3, 3),
    }


def run(args: argparse.Namespace) -> int:
    """Print (or emit as JSON) the adversarial figures."""
    if args.episodes < 1 or args.rate <= 0:
        raise ReachError(f"--episodes must be >= 1 and --rate positive, got {args.episodes} and {args.rate}")
    result = measure(args.robot, args.episodes, args.rate, args.seed, progress=not args.json)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"adversarial episodes on the mock CAN arm ({result['robot']}, {result['rate_hz']:g} Hz):")
    for key, value in result.items():
        print(f"  {key:>40}: {value}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench adversarial`."""
    parser = subparsers.add_parser(
        "adversarial", help="randomised attacks on the mock CAN arm (limits, faults within 2 periods, e-stop)")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560, six motors)")
    parser.add_argument("--episodes", type=int, default=1000, help="episodes (default 1000, a few minutes)")
    parser.add_argument("--rate", type=float, default=250.0, help="control rate in Hz (default 250)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object (no progress bar)")
    parser.set_defaults(func=run)
