"""The supervisor in deployment: the camera is cut mid-episode and the IK fallback finishes the reach.

The policy is the shipped puma560 file: on the fixed target it reaches in 13 steps with the simulator oracle
ending the episode (`--oracle-stop`), so a cut after 3 steps leaves the rest of the reach to the fallback.
"""

import json
import subprocess
import sys
from pathlib import Path

from reach_stack.cli import main

PUMA_POLICY = str(Path(__file__).parent / "policies" / "puma560-oracle.pt")  # tests/policies/README.md


def _run_cli(argv: list[str]) -> tuple[int, dict]:
    """`reach-stack ARGV` in a fresh process (the CAN threads keep their own timing); exit code, last JSON."""
    proc = subprocess.run([sys.executable, "-m", "reach_stack.cli", *argv], capture_output=True, text=True,
                          timeout=600)
    return proc.returncode, json.loads(proc.stdout.strip().splitlines()[-1])


def test_camera_cut_on_the_can_mock_arm_hands_over_to_ik_and_still_reaches(tmp_path):
    code, summary = _run_cli(["deploy", "--policy", PUMA_POLICY, "--backend", "can", "--mock", "--oracle-stop",
                              "--target", "fixed", "--fallback", "ik", "--cut-camera-after", "3", "--episodes", "1",
                              "--record", "0", "--out", str(tmp_path), "--json"])
    assert code == 0
    assert summary["success_rate"] == 1.0
    assert summary["final_distance_cm_mean"] < 2.0
    assert [s["to"] for s in summary["switches"]] == ["fallback"]
    assert "camera" in summary["switches"][0]["reason"]


def test_without_a_fallback_a_camera_cut_stops_the_arm_and_fails(tmp_path, capsys):
    code = main(["deploy", "--policy", PUMA_POLICY, "--backend", "sim", "--target", "fixed", "--oracle-stop",
                 "--fallback", "none", "--cut-camera-after", "3", "--episodes", "1", "--record", "0",
                 "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code != 0
    assert summary["faulted"] is True
    assert summary["success_rate"] == 0.0


def test_with_a_healthy_camera_the_policy_drives_and_no_switch_happens(tmp_path, capsys):
    code = main(["deploy", "--policy", PUMA_POLICY, "--backend", "sim", "--target", "fixed", "--oracle-stop",
                 "--fallback", "ik", "--episodes", "1", "--record", "0", "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0
    assert summary["success_rate"] == 1.0
    assert summary["switches"] == []
