"""`reach-stack bench can --load N` measures each rate idle and beside N busy loops it starts and stops itself.

No timing thresholds: the timing goals are measured by the benchmark, not asserted here.
"""

from __future__ import annotations

import json
import multiprocessing
import threading
import time

import pytest

from reach_stack.benchmarks.can import busy_load
from reach_stack.cli import main


@pytest.mark.parametrize("kind", ["process", "thread"])
def test_bench_can_reports_the_loop_with_and_without_load(kind: str, capsys) -> None:
    argv = ["bench", "can", "--rate", "250", "--duration", "0.3", "--load", "1", "--load-kind", kind,
            "--protocol", "mit", "--json"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    idle, loaded = result["loop"]
    assert (idle["load"], idle["load_kind"], loaded["load"], loaded["load_kind"]) == (0, None, 1, kind)
    for row in (idle, loaded):
        assert row["status_after"] == "active" and row["achieved_rate_hz"] > 0 and row["missed_periods"] >= 0
        assert row["jitter_p99_ms"] >= row["jitter_p50_ms"] >= 0
    assert result["machine"]["cpus"] >= 1 and result["machine"]["cpu_model"]
    assert multiprocessing.active_children() == []


def test_busy_loads_stop_on_exit() -> None:
    threads = threading.active_count()
    with busy_load(2, "process", max_s=5.0):
        assert len(multiprocessing.active_children()) == 2
    with busy_load(1, "thread", max_s=5.0):
        assert threading.active_count() == threads + 1
    assert multiprocessing.active_children() == [] and threading.active_count() == threads


def test_bench_can_reports_what_the_realtime_request_got(capsys) -> None:
    assert main(["bench", "can", "--rate", "250", "--duration", "0.2", "--rt-priority", "10", "--protocol", "mit",
                 "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["loop"]
    assert set(row["realtime_threads"]) == {"can-arm-rx", "can-arm-control"}
    assert all(v == "SCHED_FIFO 10" or v.startswith("refused") for v in row["realtime_threads"].values())


def test_bench_can_refuses_a_bad_priority(capsys) -> None:
    assert main(["bench", "can", "--rate", "250", "--rt-priority", "120"]) == 1
    assert "--rt-priority must be a SCHED_FIFO priority in 1..99" in capsys.readouterr().err


def test_a_refused_realtime_priority_is_reported_and_the_loop_runs(monkeypatch, caplog) -> None:
    import logging

    import hal.realtime as realtime
    from hal.arm import ArmConfig
    from hal.can.arm import CanArmConfig
    from hal.can.mock import MockCanArm
    from robots.catalogue import get_robot

    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    arm = MockCanArm(get_robot("puma560"), ArmConfig(control_rate_hz=250.0),
                     CanArmConfig(feedback_timeout_s=0.5, realtime_priority=10))
    with caplog.at_level(logging.WARNING, logger="hal.can.arm"), arm:
        ticks = len(arm.tick_times_s)
        time.sleep(0.1)
        assert len(arm.tick_times_s) > ticks
    assert set(arm.realtime_status.values()) == {"refused: [Errno 1] Operation not permitted"}
    assert "real-time priority 10 refused" in caplog.text


def test_bench_can_rt_process_reports_every_thread_and_needs_a_priority(capsys) -> None:
    assert main(["bench", "can", "--rate", "250", "--duration", "0.2", "--rt-priority", "10", "--protocol", "mit",
                 "--rt-process", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["loop"]
    assert row["rt_process"] is True
    assert set(row["realtime_threads"]) == {"can-arm-rx", "can-arm-control", "main", "mock-motor-bus"}
    assert main(["bench", "can", "--rt-process"]) == 1
    assert "pass --rt-priority P" in capsys.readouterr().err


def test_bench_can_measures_both_protocols_with_the_loop_in_a_control_process_of_its_own(capsys) -> None:
    """--control-process: the period starts are the child's control thread's; the motors run in a third process."""
    assert main(["bench", "can", "--rate", "250", "--duration", "0.5", "--protocol", "mit", "cia402",
                 "--control-process", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["loop"]
    assert [(r["protocol"], r["load"]) for r in rows] == [("mit", 0), ("cia402", 0)]
    for row in rows:
        assert row["control_process"] is True and row["status_after"] == "active", row
        assert 0.3 * 250 < row["achieved_rate_hz"] <= 251, row
        assert row["tx_frames_per_s"] > 0 and row["rx_frames_per_s"] > 0, row
        assert row["realtime_threads"] == {"control process": "normal"}
    assert multiprocessing.active_children() == []
