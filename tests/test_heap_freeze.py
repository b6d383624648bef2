"""A CAN backend freezes the heap from connect to close (`hal.realtime.freeze_heap`), so that the garbage
collector's full collections, which stop every thread of the process, do not stall the control thread for a scan
of everything loaded before (90-190 ms with torch, 20-45 periods at 250 Hz: the tail `bench adversarial` measured)."""

from __future__ import annotations

import gc

import pytest

import hal.realtime as realtime
from hal.arm import ArmConfig
from hal.can.arm import CanArmConfig
from hal.can.cia402.arm import Cia402ArmConfig
from hal.can.cia402.mock import MOCK_SDO_TIMEOUT_S, MockCia402CanArm
from hal.can.errors import CanConfigError
from hal.can.mock import MockCanArm
from hal.realtime import freeze_heap, thaw_heap
from robots.catalogue import get_robot

PUMA = get_robot("puma560")


def _tracked(obj: object) -> bool:
    """True while the collector's scans still include `obj` (frozen objects are left out of get_objects)."""
    return any(o is obj for o in gc.get_objects())


def _mit(freeze: bool) -> MockCanArm:
    return MockCanArm(PUMA, ArmConfig(), CanArmConfig(feedback_timeout_s=0.5, freeze_heap=freeze))


def _cia402(freeze: bool) -> MockCia402CanArm:
    return MockCia402CanArm(PUMA, cia402_config=Cia402ArmConfig(sdo_timeout_s=MOCK_SDO_TIMEOUT_S,
                                                                freeze_heap=freeze))


def test_freeze_heap_takes_every_live_object_out_of_later_scans_until_the_last_thaw() -> None:
    kept = {"made": ["before the freeze"]}
    assert _tracked(kept)
    assert freeze_heap() >= 1 and freeze_heap() >= 1  # two holders
    assert not _tracked(kept)
    later = {"made": ["after"]}
    assert _tracked(later)
    thaw_heap()
    assert not _tracked(kept)  # one holder left
    thaw_heap()
    assert _tracked(kept)


@pytest.mark.parametrize("make", [_mit, _cia402], ids=["mit", "cia402"])
def test_connect_freezes_what_the_process_holds_and_close_thaws_it(make) -> None:
    arm = make(True)
    kept = {"made": ["before connect"]}
    holders = realtime._holders
    with arm:
        assert not _tracked(kept) and realtime._holders == holders + 1
        arm.close()
        arm.connect()  # a reconnect holds one freeze, not two
        assert realtime._holders == holders + 1
    assert realtime._holders == holders


@pytest.mark.parametrize("make", [_mit, _cia402], ids=["mit", "cia402"])
def test_freeze_heap_false_leaves_the_collector_alone(make) -> None:
    arm = make(False)
    kept = {"made": ["before connect"]}
    frozen = gc.get_freeze_count()
    with arm:
        assert _tracked(kept)
        assert gc.get_freeze_count() == frozen


@pytest.mark.parametrize("config", [CanArmConfig, Cia402ArmConfig])
def test_freeze_heap_must_be_a_bool(config) -> None:
    with pytest.raises(CanConfigError, match="freeze_heap must be True or False"):
        if config is CanArmConfig:
            MockCanArm(PUMA, ArmConfig(), CanArmConfig(freeze_heap="yes"))  # type: ignore[arg-type]
        else:
            Cia402ArmConfig(freeze_heap="yes")  # type: ignore[arg-type]


def test_a_connect_that_fails_leaves_the_heap_thawed():
    from hal.can.errors import MotorNotAnsweringError

    arm = MockCanArm(PUMA, ArmConfig(), CanArmConfig(feedback_timeout_s=0.5, connect_timeout_s=0.2))
    arm.mock.bus.set_silent(arm.joint_map.joints[0].motor_id)  # one motor never answers the enable frame
    holders = realtime._holders
    with pytest.raises(MotorNotAnsweringError):
        arm.connect()
    assert realtime._holders == holders
    arm.close()
