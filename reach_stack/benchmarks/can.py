"""`reach-stack bench can`: the CAN control loop on simulated motors (python-can virtual bus).

Loop figures: a CanArm on a MockCanArm's motors (one per joint; six for the Puma 560) streams a
back-and-forth motion for `--duration` seconds at `--rate` Hz. Reported: achieved loop rate,
period jitter |period - 1/rate| (p50/p99, ms and % of the period), frames per second on the bus
(commands sent + feedback received), and the process CPU use (`time.process_time`, which includes
the simulated motors' thread: on hardware the drives do that part).

Load (`--load N`): each rate is measured idle and then beside N busy loops this benchmark starts
and stops itself: processes (`--load-kind process`, the default: other programs, e.g. inference
in another process) or Python threads in this process (`--load-kind thread`: inference or
rendering in the control loop's own process, which also compete for the GIL). Missed periods are
the loop's overruns. The CPU model, CPU count, load average before the run, the system's CPU use
during it and what each thread got of `--rt-priority` are reported with the figures.

Fuzz figures (`--fuzz N`): N random/corrupted frames (hal.can.mock.FrameFuzzer) injected while
the arm is connected with its motors silent: frames handled per second, how many were rejected,
whether the joint state changed and whether the receive loop survived.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import multiprocessing
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from hal.arm import Arm, ArmConfig
from hal.can.arm import CanArm, CanArmConfig, CanArmStats
from hal.can.cia402.arm import Cia402Arm, Cia402ArmConfig, Cia402ArmStats
from hal.can.cia402.mock import MOCK_SDO_TIMEOUT_S, MockCia402Arm, MockCia402CanArm
from hal.can.counters import Counters
from hal.can.mock import FrameFuzzer, MockArm, MockCanArm
from hal.can.udp import INTERFACE as UDP
from hal.process_arm import ProcessArm
from hal.realtime import request_fifo
from policies.cpu import cpu_model
from reach_stack.cli_args import nonneg_int
from reach_stack.errors import ReachError
from robots.description import RobotDescription
from robots.user_robot import resolve_robot

# Back-and-forth motion: a step of this fraction of max_step_rad on every joint, reversed each swing.
_SWING_FRACTION = 0.5
_SWING_PERIOD_S = 0.25
LOAD_KINDS = ("process", "thread")
# A busy loop checks whether to stop every this many iterations (~0.1-1 ms of Python).
_SPIN_CHUNK = 20_000
# Busy loops stop by themselves this long after the measurement should have ended [s].
_SPIN_MARGIN_S = 30.0


def _spin(stop: Any, deadline_s: float) -> None:
    """Keep one CPU busy with Python until `stop` is set or `deadline_s` (time.time()) passes."""
    while not stop.is_set() and time.time() < deadline_s:
        for _ in range(_SPIN_CHUNK):
            pass


@contextlib.contextmanager
def busy_load(n: int, kind: str, max_s: float) -> Iterator[None]:
    """N busy loops (processes or threads of this process) for the body; all stopped and joined on exit.

    max_s: the loops stop by themselves after this long plus a margin, should this process die [s].
    Raises ReachError for an unknown kind.
    """
    if kind not in LOAD_KINDS:
        raise ReachError(f"--load-kind must be one of {', '.join(LOAD_KINDS)}, got {kind!r}")
    if n <= 0:
        yield
        return
    deadline = time.time() + max_s + _SPIN_MARGIN_S
    if kind == "thread":
        stop: Any = threading.Event()
        workers: list[Any] = [threading.Thread(target=_spin, args=(stop, deadline), daemon=True) for _ in range(n)]
    else:
        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")  # forked before the arm's threads
        stop = ctx.Event()
        workers = [ctx.Process(target=_spin, args=(stop, deadline), daemon=True) for _ in range(n)]
    for worker in workers:
        worker.start()
    try:
        time.sleep(0.2)  # the loops are running before the measurement starts
        yield
    finally:
        stop.set()
        for worker in workers:
            worker.join(timeout=5.0)
            if kind == "process" and worker.is_alive():
                worker.terminate()
                worker.join(timeout=5.0)


def _cpu_times() -> tuple[float, float] | None:
    """(busy, total) jiffies of all CPUs from /proc/stat, or None where there is none."""
    try:
        with open("/proc/stat") as f:
            values = [float(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = values[3] + (values[4] if len(values) > 4 else 0.0)
    return sum(values) - idle, sum(values)


@contextlib.contextmanager
def _realtime_process(motor_thread: int | None, priority: int | None) -> Iterator[dict[str, str]]:
    """The benchmark's main thread and the mock motors' thread at SCHED_FIFO `priority` for the body (the
    main thread back to normal scheduling after): every thread of the process real-time, no GIL holder
    left to preempt. Yields what each got ({} for None)."""
    if priority is None:
        yield {}
        return
    got = {"main": request_fifo(priority, 0)}
    if motor_thread is not None:
        got["mock-motor-bus"] = request_fifo(priority, motor_thread)
    try:
        yield got
    finally:
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


PROTOCOLS = ("mit", "cia402")


@dataclass
class _Rig:
    """An enabled arm on mock motors and how to read its loop: the period starts of its control thread
    [s, perf_counter of the process it runs in], its (sent, received) frames, missed periods, the
    scheduling its threads got, and the mock motors' thread id (for --rt-process)."""

    arm: Arm | ProcessArm
    ticks: Callable[[], list[float]]
    frames: Callable[[], tuple[int, int]]
    overruns: Callable[[], int]
    realtime: Callable[[], dict[str, str]]
    motor_thread: int | None


def _frames(stats: Counters | None) -> tuple[int, int]:
    """(frames sent, frames received) by a CAN backend's counters."""
    if isinstance(stats, CanArmStats):
        return stats.commands_sent + stats.stop_frames_sent, stats.frames_received
    if isinstance(stats, Cia402ArmStats):
        return (stats.commands_sent + stats.stop_frames_sent + stats.syncs_sent,
                stats.tpdos_received + stats.heartbeats_received)
    return 0, 0


def _overruns(stats: Counters | None) -> int:
    """Missed control periods by a CAN backend's counters."""
    return stats.overruns if isinstance(stats, CanArmStats | Cia402ArmStats) else 0


@contextlib.contextmanager
def _in_process_rig(description: RobotDescription, protocol: str, rate_hz: float, priority: int | None,
                    seed: int) -> Iterator[_Rig]:
    """A MockCanArm (MIT) or MockCia402CanArm: the arm and its motors in this process, on a virtual bus."""
    config = ArmConfig(control_rate_hz=rate_hz)
    if protocol == "mit":
        arm: CanArm | Cia402Arm = MockCanArm(description, config, CanArmConfig(feedback_timeout_s=0.5,
                                                                                realtime_priority=priority), seed=seed)
    else:
        arm = MockCia402CanArm(description, config, Cia402ArmConfig(feedback_timeout_s=0.5, heartbeat_timeout_s=0.5,
                                                                          sdo_timeout_s=MOCK_SDO_TIMEOUT_S))
    with arm:
        refused = {"arm's threads": "not set: a CiA 402 arm takes a real-time priority in a control process "
                                    "of its own (--control-process)"} if priority is not None else {}

        def realtime() -> dict[str, str]:
            return dict(arm.realtime_status) if isinstance(arm, CanArm) else refused

        thread = arm.mock.bus.thread_id if isinstance(arm, MockCanArm) else None
        yield _Rig(arm, lambda: list(arm.tick_times_s), lambda: _frames(arm.stats), lambda: arm.stats.overruns,
                   realtime, thread)


def _motors_main(description: RobotDescription, protocol: str, channel: str, seed: int, ready: Any,
                 stop: Any) -> None:
    """The mock motors (MIT) or drives (CiA 402) on the udp_multicast bus `channel`, until `stop` is set."""
    motors = (MockArm(description, interface=UDP, channel=channel, seed=seed) if protocol == "mit"
              else MockCia402Arm(description, interface=UDP, channel=channel))
    with motors:
        ready.set()
        stop.wait()


@contextlib.contextmanager
def _motors_process(description: RobotDescription, protocol: str, channel: str, seed: int) -> Iterator[None]:
    """Mock motors in a process of their own for the body, as a real arm's drives are outside the deploying
    process: the load this benchmark adds to its own process then reaches neither them nor the loop."""
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    process = ctx.Process(target=_motors_main, args=(description, protocol, channel, seed, ready, stop), daemon=True)
    process.start()
    try:
        if not ready.wait(60.0):
            raise ReachError("the mock motors' process did not come up within 60 s")
        yield
    finally:
        stop.set()
        process.join(timeout=10.0)
        if process.is_alive():
            process.terminate()


@contextlib.contextmanager
def _control_process_rig(description: RobotDescription, protocol: str, rate_hz: float, priority: int | None,
                         seed: int) -> Iterator[_Rig]:
    """The arm in a control process of its own (hal.process_arm.ProcessArm, every thread of it at `priority`)
    and its mock motors in another one, on a udp_multicast bus of a random group and port; this process (and
    the --load threads) only sends the goals, as a deploying process does."""
    n = uuid.uuid4().int
    channel = f"239.74.{n % 250 + 1}.{(n >> 8) % 250 + 1}:{40000 + (n >> 16) % 20000}"
    config = ArmConfig(control_rate_hz=rate_hz)
    if protocol == "mit":
        build: Callable[[], Arm] = functools.partial(
            CanArm, description, config, CanArmConfig(interface=UDP, channel=channel, feedback_timeout_s=0.5))
    else:
        build = functools.partial(Cia402Arm, description, config, Cia402ArmConfig(
            interface=UDP, channel=channel, feedback_timeout_s=0.5, heartbeat_timeout_s=0.5,
            sdo_timeout_s=MOCK_SDO_TIMEOUT_S))
    with _motors_process(description, protocol, channel, seed):
        arm = ProcessArm(description, config, build, realtime_priority=priority)
        with arm:
            info = arm.info
            realtime = {"control process": info.realtime if info is not None else "unknown"}
            yield _Rig(arm, arm.period_starts_s, lambda: _frames(arm.stats), lambda: _overruns(arm.stats),
                       lambda: realtime, None)


def measure_loop(robot: str, rate_hz: float, duration_s: float, seed: int = 0,
                 realtime_priority: int | None = None, load: int = 0, load_kind: str = "process",
                 rt_process: bool = False, protocol: str = "mit", control_process: bool = False) -> dict[str, Any]:
    """Control-loop figures of a CAN arm (`protocol`: MIT motors or CiA 402 drives) on mock motors at `rate_hz`
    for `duration_s` seconds, beside `load` busy loops of `load_kind` ("process" or "thread", the threads in
    this process). rt_process: every thread of this process at `realtime_priority`, not only the arm's.
    control_process: the arm in a ProcessArm's child (every thread of it at `realtime_priority`), the motors
    in a third process, the load and the goals here. Raises ReachError for a bad kind or protocol."""
    if protocol not in PROTOCOLS:
        raise ReachError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    description = resolve_robot(robot)
    load_average = os.getloadavg()[0]
    rig = _control_process_rig if control_process else _in_process_rig
    with busy_load(load, load_kind, duration_s + 5.0), rig(description, protocol, rate_hz, realtime_priority,
                                                             seed) as opened:
        result = _run_loop(opened, rate_hz, duration_s, realtime_priority if rt_process else None)
    return {"robot": robot, "protocol": protocol, "motors": description.n_joints, "rate_hz": rate_hz, "load": load,
            "load_kind": load_kind if load else None, "realtime_priority": realtime_priority,
            "rt_process": rt_process, "control_process": control_process,
            "load_average_1min_before": round(load_average, 2), **result}


def _run_loop(rig: _Rig, rate_hz: float, duration_s: float, process_priority: int | None) -> dict[str, Any]:
    arm = rig.arm
    with _realtime_process(rig.motor_thread, process_priority) as process_realtime:
        swing = _SWING_FRACTION * arm.config.max_step_rad * np.ones(arm.n_joints)
        time.sleep(0.2)  # warm-up: threads started, first periods done
        n0 = len(rig.ticks())
        (tx0, rx0), overruns0 = rig.frames(), rig.overruns()
        cpu0, wall0, stat0 = time.process_time(), time.perf_counter(), _cpu_times()
        sign, next_swing = 1.0, wall0
        while (now := time.perf_counter()) - wall0 < duration_s:
            if now >= next_swing:
                arm.send_joint_delta(sign * swing)
                sign, next_swing = -sign, next_swing + _SWING_PERIOD_S
            time.sleep(0.01)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        stat1 = _cpu_times()
        ticks = np.array(rig.ticks()[n0:])
        tx, rx = (b - a for a, b in zip((tx0, rx0), rig.frames(), strict=True))
        status, overruns = arm.status.value, rig.overruns() - overruns0
        realtime = {**rig.realtime(), **process_realtime}
    period = 1.0 / rate_hz
    jitter = np.abs(np.diff(ticks) - period)
    p50, p99 = np.percentile(jitter, [50, 99])
    busy = None
    if stat0 is not None and stat1 is not None and stat1[1] > stat0[1]:
        busy = round(100 * (stat1[0] - stat0[0]) / (stat1[1] - stat0[1]), 1)
    return {
        "duration_s": round(wall, 2), "achieved_rate_hz": round((len(ticks) - 1) / (ticks[-1] - ticks[0]), 1),
        "jitter_p50_ms": round(p50 * 1e3, 3), "jitter_p99_ms": round(p99 * 1e3, 3),
        "jitter_max_ms": round(float(jitter.max()) * 1e3, 3),
        "jitter_p99_pct_of_period": round(100 * p99 / period, 1),
        "frames_per_s": round((tx + rx) / wall, 0), "tx_frames_per_s": round(tx / wall, 0),
        "rx_frames_per_s": round(rx / wall, 0),
        "cpu_pct_of_one_core": round(100 * cpu / wall, 1), "system_cpu_busy_pct": busy,
        "missed_periods": overruns, "realtime_threads": realtime, "status_after": status,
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
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise ReachError(f"--rt-priority must be a SCHED_FIFO priority in 1..99, got {args.rt_priority}")
    if args.rt_process and args.rt_priority is None:
        raise ReachError("--rt-process gives every thread of the benchmark the --rt-priority: pass --rt-priority P")
    loads = [0, args.load] if args.load else [0]
    results: dict[str, Any] = {
        "machine": {"cpu_model": cpu_model(), "cpus": os.cpu_count()},
        "loop": [measure_loop(args.robot, r, args.duration, args.seed, args.rt_priority, n, args.load_kind,
                              args.rt_process, protocol, args.control_process)
                 for protocol in args.protocol for r in args.rate for n in loads]}
    if args.fuzz:
        if args.fuzz < 0:
            raise ReachError(f"--fuzz must be a positive number of frames, got {args.fuzz}")
        results["fuzz"] = measure_fuzz(args.robot, args.fuzz, args.seed)
    if args.json:
        print(json.dumps(results))
        return 0
    machine = results["machine"]
    print(f"{machine['cpu_model']}, {machine['cpus']} CPUs")
    for loop in results["loop"]:
        load = f"load {loop['load']} busy {loop['load_kind']}(es)" if loop["load"] else "no added load"
        where = "in a control process of its own" if loop["control_process"] else "in this process"
        print(f"{loop['protocol']} CAN loop at {loop['rate_hz']:g} Hz {where}, {loop['motors']} mock motors "
              f"({loop['robot']}), {load}, {loop['duration_s']} s:")
        for key, value in loop.items():
            if key not in ("robot", "protocol", "motors", "rate_hz", "duration_s", "load", "load_kind",
                           "control_process"):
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
                        help="SCHED_FIFO priority 1..99 for the control/receive threads (Linux, needs permission; "
                             "the figures say what each thread got)")
    parser.add_argument("--rt-process", action="store_true",
                        help="with --rt-priority: also the benchmark's main thread and the mock motors' thread (the "
                             "control loop alone in a real-time process, as a separate control process would be)")
    parser.add_argument("--protocol", nargs="+", choices=PROTOCOLS, default=list(PROTOCOLS),
                        help="which CAN arms to measure: mit (MIT motors), cia402 (CiA 402 drives); default both")
    parser.add_argument("--control-process", action="store_true",
                        help="the arm's control loop in a process of its own (hal.process_arm.ProcessArm, as deploy "
                             "--control-process runs it) and the mock motors in another, on a udp_multicast bus; the "
                             "--load threads stay in this one; with --rt-priority every thread of the control "
                             "process is real-time")
    parser.add_argument("--load", type=nonneg_int, default=0, metavar="N",
                        help="also measure each rate beside N busy loops started and stopped by the benchmark")
    parser.add_argument("--load-kind", choices=LOAD_KINDS, default="process",
                        help="busy processes (other programs) or Python threads in this process (work sharing the "
                             "control loop's process and its GIL); default process")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
