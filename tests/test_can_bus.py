"""Opening buses the python-can way: explicit arguments, else python-can's environment and config."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hal.can.bus import open_bus
from hal.can.errors import CanBusError
from hal.can.mock import unique_channel


def test_explicit_arguments_open_that_bus() -> None:
    channel = unique_channel("test-bus")
    bus = open_bus(interface="virtual", channel=channel, bitrate=500_000)
    try:
        assert bus.channel_id == channel
    finally:
        bus.shutdown()


def test_missing_arguments_come_from_python_can_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    channel = unique_channel("test-env")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    bus = open_bus()
    try:
        assert type(bus).__name__ == "VirtualBus" and bus.channel_id == channel
    finally:
        bus.shutdown()


def test_python_can_config_variable_is_honoured(monkeypatch: pytest.MonkeyPatch) -> None:
    channel = unique_channel("test-config")
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"interface": "virtual", "channel": channel}))
    bus = open_bus()
    try:
        assert bus.channel_id == channel
    finally:
        bus.shutdown()


def test_an_unknown_interface_lists_the_valid_ones() -> None:
    with pytest.raises(CanBusError, match="'nope' is not available.*Valid interfaces: .*socketcan.*virtual"):
        open_bus(interface="nope", channel="x")


def test_no_interface_anywhere_says_how_to_configure_one(tmp_path) -> None:
    # A clean environment and HOME, so no ~/.canrc or CAN_* variable of this machine leaks in.
    code = ("from hal.can.bus import open_bus\n"
            "try:\n    open_bus()\nexcept Exception as e:\n    print(type(e).__name__, e)\n")
    env = {"HOME": str(tmp_path), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.startswith("CanBusError no CAN interface given and none configured")
    assert "CAN_INTERFACE" in out


def test_an_unknown_channel_is_a_clear_error() -> None:
    with pytest.raises(CanBusError, match="cannot open CAN channel 'can-does-not-exist' on interface 'socketcan'"):
        open_bus(interface="socketcan", channel="can-does-not-exist")
