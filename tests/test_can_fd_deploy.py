"""CAN FD through `ArmSpec`, `reach-stack deploy` and `reach-stack mock-arm`: settings reach the CAN arm, FD frames
go over the mock's virtual FD bus, bad combinations are refused before anything connects."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest

import reach_stack.deploy as deploy_module
from hal.errors import ArmSpecError
from hal.open_arm import ArmSpec, open_arm
from reach_stack.cli import main
from robots.catalogue import get_robot

ORACLE_PUMA = str(Path(__file__).parent / "policies" / "puma560-oracle.pt")  # tests/policies/README.md

PUMA = get_robot("puma560")


@pytest.fixture
def no_backend(monkeypatch):
    """Fails the test if a backend is opened."""

    def spy(*args, **kwargs):
        raise AssertionError("a backend was opened for input that should have been refused")

    monkeypatch.setattr(deploy_module, "open_backend", spy)


def test_the_spec_opens_a_mock_arm_on_an_fd_bus() -> None:
    spec = ArmSpec(backend="can", mock=True, fd=True, bitrate=1_000_000, data_bitrate=5_000_000)
    opened = open_arm(PUMA, spec)
    try:
        cfg = opened.can_config
        assert (cfg.fd, cfg.bitrate, cfg.data_bitrate) == (True, 1_000_000, 5_000_000)
        assert opened.arm.bus.protocol is can.CanProtocol.CAN_FD
    finally:
        opened.close()


def test_bitrate_switch_reaches_the_can_config() -> None:
    opened = open_arm(PUMA, ArmSpec(backend="can", mock=True, fd=True, bitrate_switch=False))
    try:
        assert opened.can_config.bitrate_switch is False
    finally:
        opened.close()


@pytest.mark.parametrize(("kwargs", "says"), [
    ({"backend": "can", "data_bitrate": 5_000_000}, "CAN FD settings: set fd=True"),
    ({"backend": "can", "bitrate_switch": True}, "CAN FD settings: set fd=True"),
    ({"backend": "can", "fd": True, "bitrate": 1_000_000, "data_bitrate": 500_000}, "below bitrate"),
    ({"backend": "can", "fd": True, "data_bitrate": 0}, "data_bitrate must be a positive integer"),
    ({"backend": "can", "fd": "yes"}, "fd must be True or False"),
    ({"backend": "sim", "fd": True}, "backend 'sim' has none"),
    ({"backend": "can", "mock": True, "protocol": "cia402", "fd": True}, "MIT motors only"),
])
def test_bad_fd_settings_are_refused(kwargs, says: str) -> None:
    with pytest.raises(ArmSpecError, match=says):
        ArmSpec(**kwargs)


def test_deploy_reaches_through_the_mock_arm_on_an_fd_bus(tmp_path, capsys, quick_target) -> None:
    rc = main(["deploy", "--backend", "can", "--mock", "--fd", "--bitrate", "1000000", "--data-bitrate", "5000000",
               "--policy", ORACLE_PUMA, "--oracle-stop", "--target", *quick_target, "--episodes",
               "1", "--record", "0", "--hold-after-stop", "0.05", "--json", "--out", str(tmp_path)])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and summary["backend"] == "can+mock" and not summary["faulted"]
    assert summary["episodes"] == 1
    frames = [line for line in (tmp_path / "can_log.asc").read_text().splitlines() if " Rx " in line]
    assert frames and all(" CANFD " in line for line in frames)  # commands and feedback: FD frames only


@pytest.mark.parametrize(("extra", "says"), [
    (["--data-bitrate", "5000000"], "set fd=True too"),
    (["--fd", "--bitrate", "1000000", "--data-bitrate", "500000"], "below bitrate"),
    (["--fd", "--protocol", "cia402"], "MIT motors only"),
])
def test_deploy_refuses_a_bad_fd_combination_before_connecting(tmp_path, capsys, no_backend, extra, says) -> None:
    rc = main(["deploy", "--backend", "can", "--mock", *extra, "--policy", ORACLE_PUMA, "--oracle-stop",
               "--episodes", "1", "--out", str(tmp_path)])
    assert rc == 1 and says in capsys.readouterr().err


def test_mock_arm_serves_fd_motors_and_refuses_fd_drives(capsys) -> None:
    assert main(["mock-arm", "--fd", "--data-bitrate", "5000000", "--duration", "0.1"]) == 0
    assert "(CAN FD)" in capsys.readouterr().out
    assert main(["mock-arm", "--protocol", "cia402", "--fd", "--duration", "0.1"]) == 1
    assert "MIT motors only" in capsys.readouterr().err
    assert main(["mock-arm", "--data-bitrate", "5000000", "--duration", "0.1"]) == 1
    assert "set fd=True too" in capsys.readouterr().err
