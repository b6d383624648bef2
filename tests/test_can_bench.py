"""`reach-stack bench can` runs end to end and reports consistent figures."""

from __future__ import annotations

import json

from reach_stack.cli import main


def test_bench_can_reports_loop_and_fuzz_figures(capsys) -> None:
    assert main(["bench", "can", "--rate", "250", "--duration", "0.5", "--fuzz", "300", "--protocol", "mit",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    (loop,) = result["loop"]
    assert loop["motors"] == 6 and loop["status_after"] == "active"
    assert 0.5 * 250 < loop["achieved_rate_hz"] <= 251
    assert loop["tx_frames_per_s"] > 0 and loop["rx_frames_per_s"] > 0 and loop["cpu_pct_of_one_core"] > 0
    fuzz = result["fuzz"]
    assert fuzz["received"] == fuzz["rejected"] == 300
    assert fuzz["state_changed"] is False and fuzz["receive_loop_alive"] is True


def test_bench_can_refuses_a_non_positive_rate(capsys) -> None:
    assert main(["bench", "can", "--rate", "0"]) == 1
    assert "--rate and --duration must be positive" in capsys.readouterr().err
