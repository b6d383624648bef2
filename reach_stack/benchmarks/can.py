"""`reach-stack bench can`: the CAN control loop on simulated motors (python-can virtual bus).

Loop figures: a CanArm on a MockCanArm's motors (one per joint; six for the Puma 560) streams a
back-and-forth motion for `--duration` seconds at `--rate` Hz. Reported: achieved loop rate,
period jitter |period - 1/rate| (p50/p99, ms and % of the period), frames per second on the bus
(commands sent + feedback received), and the process CPU use (`time.process_time`, which includes
the simulated motors' thread: on hardware the drives do that part).

Fuzz figures (`--fuzz N`): N random/corrupted frames (hal.can.mock.FrameFuzzer) injected while
the arm is connected with its motors silent: frames handled per second, how many were rejected,
whether the joint state changed and whether the receive loop survived.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import can
import numpy as np

from hal.arm import ArmConfig
from hal.can.arm import CanArmConfig
from hal.can.mock import FrameFuzzer, MockCanArm
from reach_stack.errors import ReachError
from robots.user_robot import resolve_robot

# Back-and-forth motion: a step of this fraction of max_step_rad on every joint, reversed each swing.
_SWING_FRACTION = 0.5
_SWING_PERIOD_S = 0.25


def measure_loop(robot: str, rate_hz: float, duration_s: float, seed: int = 0,
                 realtime_priority: int | None = None) -> dict[str, Any]:
    """Control-loop figures of a CanArm on simulated motors at `rate_hz` for `duration_s` seconds."""
    description = resolve_robot(robot)
    can_config = CanArmConfig(feedback_timeout_s=0.5, realtime_priority=realtime_priority)
    arm = MockCanArm(description, ArmConfig(control_rate_hz=rate_hz), can_config, seed=seed)
    with arm:
        swing = _SWING_FRACTION * arm.config.max_step_rad * np.ones(arm.n_joints)
        time.sleep(0.2)  # warm-up: threads started, first periods done
        n0 = len(arm.tick_times_s)
        tx0, rx0 = arm.stats.commands_sent + arm.stats.stop_frames_sent, arm.stats.frames_received
        cpu0, wall0 = time.process_time(), time.perf_counter()
        sign, next_swing = 1.0, wall0
        while (now := time.perf_counter()) - wall0 < duration_s:
            if now >= next_swing:
                arm.send_joint_delta(sign * swing)
                sign, next_swing = -sign, next_swing + _SWING_PERIOD_S
            time.sleep(0.01)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        ticks = np.array(list(arm.tick_times_s)[n0:])
        tx = arm.stats.commands_sent + arm.stats.stop_frames_sent - tx0
        rx = arm.stats.frames_received - rx0
        status, overruns = arm.status.value, arm.stats.overruns
    period = 1.0 / rate_hz
    jitter = np.abs(np.diff(ticks) - period)
    p50, p99 = np.percentile(jitter, [50, 99])
    return {
        "robot": robot, "motors": description.n_joints, "rate_hz": rate_hz, "duration_s": round(wall, 2),
        "realtime_priority": realtime_priority, "load_average_1min": round(os.getloadavg()[0], 2),
        "achieved_rate_hz": round((len(ticks) - 1) / (ticks[-1] - ticks[0]), 1),
        "jitter_p50_ms": round(p50 * 1e3, 3), "jitter_p99_ms": round(p99 * 1e3, 3),
        "jitter_p99_pct_of_period": round(100 * p99 / period, 1),
        "frames_per_s": round((tx + rx) / wall, 0), "tx_frames_per_s": round(tx / wall, 0),
        "rx_frames_per_s": round(rx / wall, 0),
        "cpu_pct_of_one_core": round(100 * cpu / wall, 1), "overruns": overruns, "status_after": status,
    }


def measure_fuzz(robot: str, n_frames: int, seed: int = 0) -> dict[str, Any]:
    """Receive-path figures for `n_frames` random/corrupted frames (none of them genuine feedback)."""
    description = resolve_robot(robot)
    arm = MockCanArm(description, can_config=CanArmConfig(feedback_timeout_s=3600.0), seed=seed)
    with arm:
        for motor in arm.mock.motors:
            arm.mock.bus.set_silent(motor.motor_id)
        time.sleep(0.05)
        fuzzer = FrameFuzzer(arm.joint_map, seed=seed)
        frames = fuzzer.frames(n_frames)
        before, stats0 = arm.read_state(), (arm.stats.frames_received, arm.stats.rejected)
        injector = can.Bus(interface="virtual", channel=arm.mock.channel)
        start = time.perf_counter()
        try:
            for msg in frames:
                injector.send(msg)
            deadline = start + max(30.0, n_frames / 1000.0)
            while arm.stats.frames_received - stats0[0] < n_frames and time.perf_counter() < deadline:
                time.sleep(0.005)
        finally:
            injector.shutdown()
        elapsed = time.perf_counter() - start
        after = arm.read_state()
        received = arm.stats.frames_received - stats0[0]
        rejected = arm.stats.rejected - stats0[1]
        arm.mock.bus.clear_faults()
        t_alive = time.perf_counter() + 2.0
        accepted = arm.stats.feedback_accepted
        while arm.stats.feedback_accepted == accepted and time.perf_counter() < t_alive:
            time.sleep(0.005)
        alive = arm.stats.feedback_accepted > accepted
    return {
        "robot": robot, "fuzz_frames": n_frames, "lookalikes_left_out": fuzzer.skipped,
        "received": received, "rejected": rejected,
        "state_changed": bool(not np.array_equal(after.positions_rad, before.positions_rad)
                              or after.timestamp_s != before.timestamp_s),
        "receive_loop_alive": alive, "frames_per_s": round(received / elapsed, 0),
    }


def run(args: argparse.Namespace) -> int:
    """Print (or emit as JSON) the CAN loop and fuzz figures."""
    if min(args.rate) <= 0 or args.duration <= 0:
        raise ReachError(f"--rate and --duration must be positive, got {args.rate} Hz and {args.duration} s")
    results: dict[str, Any] = {"loop": [measure_loop(args.robot, r, args.duration, args.seed, args.rt_priority)
                                        for r in args.rate]}
    if args.fuzz:
        if args.fuzz < 0:
            raise ReachError(f"--fuzz must be a positive number of frames, got {args.fuzz}")
        results["fuzz"] = measure_fuzz(args.robot, args.fuzz, args.seed)
    if args.json:
        print(json.dumps(results))
        return 0
    for loop in results["loop"]:
        print(f"CAN loop at {loop['rate_hz']:g} Hz, {loop['motors']} mock motors ({loop['robot']}), "
              f"{loop['duration_s']} s:")
        for key, value in loop.items():
            if key not in ("robot", "motors", "rate_hz", "duration_s"):
                print(f"  {key:>26}: {value}")
    if "fuzz" in results:
        print("receive-path fuzz:")
        for key, value in results["fuzz"].items():
            print(f"  {key:>26}: {value}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench can`."""
    parser = subparsers.add_parser("can", help="CAN control loop on simulated motors (rate, jitter, frames/s, CPU)")
    parser.add_argument("--robot", default="puma560", help="catalogue robot name or a user robot config .toml/.json "
                        "(default: puma560, six motors)")
    parser.add_argument("--rate", type=float, nargs="+", default=[250.0, 500.0],
                        help="control rate(s) in Hz (default: 250 500)")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per rate (default 5)")
    parser.add_argument("--fuzz", type=int, default=0, metavar="N",
                        help="also inject N random/corrupted frames (e.g. 100000)")
    parser.add_argument("--rt-priority", type=int, default=None, metavar="P",
                        help="SCHED_FIFO priority 1..99 for the control/receive threads (Linux, needs permission)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
