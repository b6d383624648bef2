"""`hal.process_arm.ProcessArm`: a CAN arm's control loop in a process of its own, behind the same interface.

The motors are the mock's, in this process, on a python-can `udp_multicast` bus (it crosses processes); the
CanArm (front and driver threads) runs in the child. Each test uses a multicast group and port of its own.
"""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid

import numpy as np
import pytest

from hal.arm import ArmConfig
from hal.can.arm import CanArm, CanArmConfig, CanArmStats
from hal.can.mock import MockArm
from hal.errors import (
    ArmFaultError,
    ArmNotActiveError,
    ArmSpecError,
    ArmStoppedError,
    InvalidCommandError,
    NotConnectedError,
)
from hal.open_arm import ArmSpec
from hal.process_arm import ProcessArm
from hal.types import ArmStatus
from robots.catalogue import get_robot

PUMA = get_robot("puma560")
FEEDBACK_TIMEOUT_S = 0.5  # a loaded 2-core machine can stall the mock motors' thread for a tenth of a second


def _channel() -> str:
    """A multicast group and port of this test's own (parallel tests never share a bus)."""
    n = uuid.uuid4().int
    return f"239.74.{n % 250 + 1}.{(n >> 8) % 250 + 1}:{40000 + (n >> 16) % 20000}"


def _process_arm(channel: str, **config: object) -> ProcessArm:
    cfg = ArmConfig(**config)
    can_config = CanArmConfig(interface="udp_multicast", channel=channel, feedback_timeout_s=FEEDBACK_TIMEOUT_S)
    return ProcessArm(PUMA, cfg, functools.partial(CanArm, PUMA, cfg, can_config))


@pytest.fixture()
def rig():
    """(mock motors, a connected and enabled ProcessArm driving them); both closed afterwards."""
    channel = _channel()
    with MockArm(PUMA, interface="udp_multicast", channel=channel) as motors:
        arm = _process_arm(channel)
        try:
            arm.connect()
            arm.enable()
            yield motors, arm
        finally:
            arm.close()


def test_the_child_runs_the_front_its_commands_move_the_motors_and_its_checks_raise_here(rig):
    motors, arm = rig
    assert arm.status is ArmStatus.ACTIVE and arm.info is not None and arm.info.pid != os.getpid()
    start = arm.read_state().positions_rad
    applied = arm.send_joint_delta(np.full(6, 0.05))
    np.testing.assert_allclose(applied, 0.05)
    state = arm.settle(timeout_s=5.0)
    np.testing.assert_allclose(state.positions_rad, start + 0.05, atol=2e-3)
    np.testing.assert_allclose(motors.joint_positions(), start + 0.05, atol=2e-3)  # the motors moved
    np.testing.assert_allclose(arm.goal_rad, start + 0.05)
    capped = arm.send_joint_delta(np.full(6, 10.0))  # the front's step cap, applied in the child
    np.testing.assert_allclose(capped, arm.config.max_step_rad)
    with pytest.raises(InvalidCommandError, match="shape"):
        arm.send_joint_delta(np.zeros(5))
    with pytest.raises(InvalidCommandError):
        arm.send_joint_delta(np.full(6, np.nan))
    stats = arm.stats
    assert isinstance(stats, CanArmStats) and stats.commands_sent > 0 and stats.feedback_accepted > 0


def test_its_lifecycle_is_the_fronts_from_a_new_arm_to_a_closed_one():
    channel = _channel()
    with MockArm(PUMA, interface="udp_multicast", channel=channel):
        arm = _process_arm(channel)
        assert arm.status is ArmStatus.DISCONNECTED
        with pytest.raises(NotConnectedError, match="connect"):
            arm.read_state()
        with pytest.raises(NotConnectedError):
            arm.send_joint_delta(np.zeros(6))
        with pytest.raises(NotConnectedError):
            arm.enable()
        assert arm.connect() is arm and arm.connect() is arm  # a second connect is a no-op: one child
        assert arm.status is ArmStatus.INACTIVE
        with pytest.raises(ArmNotActiveError, match="enable"):
            arm.send_joint_delta(np.zeros(6))
        arm.enable()
        arm.disable()
        assert arm.status is ArmStatus.INACTIVE
        with pytest.raises(RuntimeError, match="boom"), arm as entered:  # enables; closes on the way out
            assert entered is arm and arm.status is ArmStatus.ACTIVE
            raise RuntimeError("boom")
        assert arm.status is ArmStatus.DISCONNECTED
        arm.close()  # idempotent
        with pytest.raises(NotConnectedError):
            arm.read_state()


def test_stop_latches_in_the_child_until_reset_fault(rig):
    _, arm = rig
    arm.send_joint_delta(np.full(6, 0.05))
    arm.stop("test stop")
    assert arm.status is ArmStatus.FAULT and arm.fault_reason == "test stop"
    with pytest.raises(ArmStoppedError, match="test stop"):
        arm.send_joint_delta(np.zeros(6))
    deadline = time.monotonic() + 2.0
    while arm.is_moving and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not arm.is_moving  # braked to rest
    arm.reset_fault()
    arm.enable()
    assert arm.status is ArmStatus.ACTIVE
    arm.send_joint_delta(np.full(6, 0.01))


def test_a_killed_control_process_reads_as_a_fault_and_refuses_commands(rig):
    _, arm = rig
    assert arm.info is not None
    os.kill(arm.info.pid, signal.SIGKILL)
    deadline = time.monotonic() + 5.0
    while arm.status is not ArmStatus.FAULT and time.monotonic() < deadline:
        time.sleep(0.01)
    assert arm.status is ArmStatus.FAULT
    assert "ended (exit code -9)" in arm.fault_reason
    with pytest.raises(ArmFaultError, match="control process"):
        arm.send_joint_delta(np.zeros(6))
    with pytest.raises(ArmFaultError, match="control process"):
        arm.read_state()
    arm.stop("after the child died")  # no-op: nothing left to stop
    arm.close()
    assert arm.status is ArmStatus.DISCONNECTED


def test_when_the_parent_dies_the_control_process_stops_and_disables_the_drives(tmp_path):
    """The deploying process is killed mid-move: its control process sees the pipe close, stops the arm,
    lets it brake and closes it, which disables the drives."""
    channel = _channel()
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import functools, sys, time
        import numpy as np
        from hal.arm import ArmConfig
        from hal.can.arm import CanArm, CanArmConfig
        from hal.process_arm import ProcessArm
        from robots.catalogue import get_robot

        if __name__ == "__main__":
            puma = get_robot("puma560")
            cfg = ArmConfig(command_timeout_s=None)  # only the dead parent may stop it
            can_cfg = CanArmConfig(interface="udp_multicast", channel={channel!r}, feedback_timeout_s=0.5)
            arm = ProcessArm(puma, cfg, functools.partial(CanArm, puma, cfg, can_cfg)).connect()
            arm.enable()
            arm.send_joint_delta(np.full(6, 0.1))
            print(arm.info.pid, flush=True)
            time.sleep(60)
    """))
    with MockArm(PUMA, interface="udp_multicast", channel=channel) as motors:
        parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
        try:
            child_pid = int(parent.stdout.readline())
            deadline = time.monotonic() + 10.0
            while not all(m.enabled for m in motors.motors) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert all(m.enabled for m in motors.motors)
            parent.kill()
            parent.wait(timeout=10)
            deadline = time.monotonic() + 10.0
            while any(m.enabled for m in motors.motors) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert not any(m.enabled for m in motors.motors), "the orphaned control process left the drives enabled"
            deadline = time.monotonic() + 10.0
            while _alive(child_pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not _alive(child_pid), "the orphaned control process did not exit"
        finally:
            parent.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purpose
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_a_child_that_cannot_open_its_bus_raises_its_error_here_and_leaves_nothing_running():
    arm = ProcessArm(PUMA, ArmConfig(), functools.partial(
        CanArm, PUMA, ArmConfig(), CanArmConfig(interface="udp_multicast", channel="not-an-address")))
    with pytest.raises(Exception, match="not-an-address"):
        arm.connect()
    assert arm.status is ArmStatus.DISCONNECTED
    with pytest.raises(NotConnectedError):
        arm.read_state()
    arm.close()  # idempotent, nothing to close


def test_arm_spec_takes_the_control_process_for_a_real_can_arm_only():
    ArmSpec(backend="can", interface="udp_multicast", channel="239.0.0.1", control_process=True,
            realtime_priority=50)
    with pytest.raises(ArmSpecError, match="mock-arm --interface udp_multicast"):
        ArmSpec(backend="can", mock=True, control_process=True)
    with pytest.raises(ArmSpecError, match="control_process"):
        ArmSpec(backend="sim", control_process=True)
    with pytest.raises(ArmSpecError, match="1..99"):
        ArmSpec(backend="can", interface="udp_multicast", realtime_priority=0)
    with pytest.raises(ArmSpecError, match="1..99"):
        ArmSpec(backend="sim", realtime_priority=10)
