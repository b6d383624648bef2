"""`reach-stack bench adversarial` runs end to end and reports its figures."""

from __future__ import annotations

import json

import pytest

from reach_stack.cli import main


def test_bench_adversarial_reports_its_figures(capsys) -> None:
    assert main(["bench", "adversarial", "--episodes", "6", "--seed", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 6 and sum(result["cases"].values()) <= 6
    assert result["beyond_limits"] == 0
    for key in ("estop_goal_ms", "estop_failing_goal_ms", "uncaught_exceptions", "exception_examples"):
        assert key in result
    assert set(result["fault_latency_p99_ms"]) == {"forged", "following", "foreign"}
    json.loads(json.dumps(result), parse_constant=_refuse)  # strict JSON: no Infinity or NaN tokens


def _refuse(token: str) -> None:
    raise AssertionError(f"non-JSON token {token} in the benchmark's output")


def test_bench_adversarial_help_and_bad_arguments(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["bench", "adversarial", "--help"])
    assert "--episodes" in capsys.readouterr().out
    assert main(["bench", "adversarial", "--episodes", "0"]) == 1
    assert "--episodes must be >= 1" in capsys.readouterr().err
