"""Hardware-in-the-loop: a trained policy through `CanArm` to the mock arm on a virtual bus, vs the sim backend.

The policy is the puma560 test policy (`tests/policies/puma560-oracle.pt`): on the fixed target it reaches in 13 steps,
greedy, with the simulator oracle ending the episode (it has no stop action: `--oracle-stop`). The sim-vs-CAN
comparison deploys it to the `quick_target` (tests/conftest.py), which it reaches in 4 steps: a deploy on the
mock CAN arm runs in real control periods, about 90 of them for each 5-degree step.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

import reach_stack.deploy as deploy_module
from hal.can.codec import get_codec
from hal.can.joint_map import JointMap
from hal.open_arm import ArmSpec
from hal.types import ArmStatus
from policies.checkpoint import load_checkpoint
from reach_stack.cli import main
from reach_stack.deploy import deploy_env, open_backend, run_episode
from reach_stack.policy_files import checkpoint_policy
from robots.catalogue import get_robot

pytestmark = pytest.mark.slow

PUMA = get_robot("puma560")
PUMA_POLICY = Path(__file__).parent / "policies" / "puma560-oracle.pt"  # it reaches the fixed target (module docstring)
SUCCESS_TOLERANCE = 0.05  # the "within 5 points" of the sim backend



def _cli_json(argv: list[str]) -> tuple[int, dict]:
    """Run `reach-stack ARGV` in a fresh process, as a user would; its exit code and the JSON it printed last.

    A fresh process also keeps the CAN control and mock threads clear of this test process's
    leftovers (trained models, garbage, pytest's capture), so their timing is the CLI's own.
    """
    proc = subprocess.run([sys.executable, "-m", "reach_stack.cli", *argv], capture_output=True, text=True,
                          timeout=900)
    lines = proc.stdout.strip().splitlines()
    assert lines, f"`reach-stack {argv[0]}` printed no JSON (exit {proc.returncode}); stderr: {proc.stderr[-2000:]}"
    return proc.returncode, json.loads(lines[-1])


def _cli_json_in_process(argv: list[str]) -> tuple[int, dict]:
    """Run the CLI in this process (for tests that patch its internals); exit code and last JSON line."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    lines = out.getvalue().strip().splitlines()
    assert lines, f"`reach-stack {argv[0]}` printed no JSON (exit {code}); stderr: {err.getvalue()[-2000:]}"
    return code, json.loads(lines[-1])


def _deploy_argv(out, backend: str, *extra: str, target: tuple[str, ...] = ("fixed",)) -> list[str]:
    argv = ["deploy", "--policy", str(PUMA_POLICY), "--robot", "puma560", "--backend", backend, "--target", *target,
            "--json", "--out", str(out), "--oracle-stop", *extra]
    return argv + (["--mock"] if backend == "can" else [])


@pytest.fixture(scope="module")
def sim_and_can(tmp_path_factory, quick_target):
    """The same 3 episodes at the quick target deployed through the sim backend (in this process: it runs no threads)
    and through CAN to the mock arm (in a fresh process, `_cli_json`); none recorded (no test reads a video)."""
    out = tmp_path_factory.mktemp("deploy")
    results = {}
    for backend, cli in (("sim", _cli_json_in_process), ("can", _cli_json)):
        code, summary = cli(_deploy_argv(out / backend, backend, "--episodes", "3", "--record", "0",
                                         target=quick_target))
        assert code == 0, summary
        results[backend] = summary
    return results


def test_can_mock_deploy_succeeds_within_five_points_of_sim(sim_and_can):
    sim, can_mock = sim_and_can["sim"], sim_and_can["can"]
    assert sim["episodes"] == can_mock["episodes"] == 3
    assert sim["success_rate"] > 0.0, "the policy never reaches in sim: the comparison would be vacuous"
    assert abs(can_mock["success_rate"] - sim["success_rate"]) <= SUCCESS_TOLERANCE, (sim, can_mock)
    assert can_mock["backend"] == "can+mock" and not can_mock["faulted"]
    assert sim["revisit_guard"] and can_mock["revisit_guard"]  # deploy's default
    assert isinstance(can_mock["revised_actions"], int) and can_mock["revised_actions"] >= 0
    # both distances are the simulator's truth (the pybullet arm, the mock's plant), and the report says so
    assert sim["distance_source"] == can_mock["distance_source"] == "simulator ground truth"


def test_can_log_replays_with_python_can_and_holds_command_frames(sim_and_can):
    log_path = sim_and_can["can"]["can_log"]
    assert log_path.endswith(".asc")
    jmap = JointMap.default_for(PUMA)
    codecs = {j.motor_id: get_codec(jmap.codec, j.motor_model) for j in jmap.joints}
    commands = {motor_id: 0 for motor_id in codecs}
    feedback_ids = {j.feedback_id for j in jmap.joints}
    feedback = 0
    for msg in can.LogReader(log_path):
        if msg.arbitration_id in codecs and codecs[msg.arbitration_id].classify(bytes(msg.data)) is None:
            commands[msg.arbitration_id] += 1
        feedback += msg.arbitration_id in feedback_ids
    assert all(n > 100 for n in commands.values()), commands  # every motor streamed setpoints
    assert feedback > 0


def test_deploy_to_a_mock_arm_with_longer_links_runs_and_reports_its_distance(tmp_path):
    # random target, episode seed 98771 (in a held-out set of docs/results/oracle-policies.md): on the x1.1 arm seen
    # by the nominal camera the shipped policy reaches it in 6 steps (1.6 cm in sim, 1.9 cm on the mock arm),
    # where most targets run to the 75-step limit
    code, summary = _cli_json(_deploy_argv(tmp_path, "can", "--episodes", "1", "--link-scale", "1.1", "--seed",
                                           "98771", "--record", "0", target=("random",)))
    assert code == 0 and not summary["faulted"], summary
    assert summary["link_scale"] == 1.1 and np.isfinite(summary["final_distance_cm_mean"])
    print(f"link scale 1.1 (policy trained on the nominal arm): final distance "
          f"{summary['final_distance_cm_mean']:.2f} cm, success {summary['success_rate']:.0%}")


class _SilenceMotorAt:
    """A policy wrapper: the mock arm's motor of joint `joint` stops answering just before step `step`.

    `arm_of()` gives the MockCanArm when the fault fires (the CLI builds the policy before the arm).
    """

    def __init__(self, policy, arm_of, joint: int, step: int) -> None:
        self.policy, self.arm_of, self.joint, self.step, self.calls = policy, arm_of, joint, step, 0

    def act(self, obs):
        self._tick()
        return self.policy.act(obs)

    def reset(self) -> None:
        self.policy.reset()

    def q_values(self, obs):
        """Counted too: the revisit guard (deploy's default) and the supervisor pick from the Q-values."""
        self._tick()
        return self.policy.q_values(obs)

    def _tick(self) -> None:
        self.calls += 1
        if self.calls == self.step:
            mock = self.arm_of().mock
            mock.bus.set_silent(mock.joint_map.motor_ids[self.joint])


def test_a_silent_motor_mid_episode_stops_the_arm_and_ends_the_episode_as_a_fault():
    checkpoint = load_checkpoint(PUMA_POLICY, expect={"robot": "puma560"})
    opened, scene = open_backend(PUMA, ArmSpec(backend="can", mock=True))
    arm = opened.arm
    try:
        env = deploy_env(opened, scene, checkpoint.metadata, "fixed", oracle_stop=True)
        silent_id = arm.mock.joint_map.motor_ids[2]
        policy = _SilenceMotorAt(checkpoint_policy(checkpoint), lambda: arm, joint=2, step=3)
        report = run_episode(env, policy, seed=0)
        assert report.ended_by.startswith("fault"), report.ended_by
        assert "watchdog" in report.ended_by and str(silent_id) in report.ended_by
        assert report.steps <= 3  # the policy was not stepped after the fault
        assert arm.status is ArmStatus.FAULT
        assert arm.stats.stop_frames_sent >= PUMA.n_joints
        # the stop frames disable every drive; each mock drive handles its frames in its own thread, so the
        # last one may still be in flight when the count is read: allow it a few control periods
        deadline = time.monotonic() + 0.5
        while any(m.enabled for m in arm.mock.motors) and time.monotonic() < deadline:
            time.sleep(0.005)
        assert not any(m.enabled for m in arm.mock.motors), [m.enabled for m in arm.mock.motors]
    finally:
        arm.close()


def test_deploy_cli_exits_non_zero_and_stops_after_a_fault(tmp_path, monkeypatch):
    opened = []
    real_open, real_greedy = deploy_module.open_backend, deploy_module.checkpoint_policy

    def open_and_remember(*args):
        opened.append(real_open(*args))
        return opened[-1]

    def faulting_policy(checkpoint, threads=None):
        return _SilenceMotorAt(real_greedy(checkpoint, threads), lambda: opened[0][0].arm, joint=0, step=2)

    monkeypatch.setattr(deploy_module, "open_backend", open_and_remember)
    monkeypatch.setattr(deploy_module, "checkpoint_policy", faulting_policy)
    argv = _deploy_argv(tmp_path, "can", "--episodes", "3", "--record", "0")
    code, summary = _cli_json_in_process(argv)
    assert code == 1
    assert summary["faulted"] and summary["episodes"] == 1  # no episode started after the fault
    assert opened[0][0].arm.status is ArmStatus.DISCONNECTED  # closed on the way out


def test_deploy_refuses_the_policy_on_another_robot_before_connecting(tmp_path, capsys, monkeypatch):
    def must_not_open(*args):
        raise AssertionError("a backend was opened for a policy of another robot")

    monkeypatch.setattr(deploy_module, "open_backend", must_not_open)
    assert main(_deploy_argv(tmp_path, "can", "--robot", "rv6sl")) == 1
    assert "robot: checkpoint has 'puma560', expected 'rv6sl'" in capsys.readouterr().err


def test_demo_on_an_already_trained_run_evaluates_and_deploys_over_can(tiny_training, tmp_path):
    """`reach-stack demo --resume` with the step budget already spent skips training, then evals and deploys.

    The run is a tiny one in the shipped policy's task (fine actions, joint input, the oracle's ends) whose
    best checkpoint is the shipped puma560 file, so the demo evaluates and deploys a policy that reaches.
    """
    run = tmp_path / "run"
    trained, _ = tiny_training.train(run, steps=50, epoch_steps=50, eval_every_steps=50, eval_episodes=1,
                                     checkpoint_every_steps=50, action_set="fine", joint_input=True,
                                     terminate_on_success=True)
    shutil.copy(PUMA_POLICY, run / "checkpoints" / "best.pt")
    code, summary = _cli_json(["demo", "--steps", str(trained.env_steps), "--resume", "--out", str(tmp_path),
                               "--no-progress", "--json"])
    assert code == 0, summary
    assert summary["train_steps"] == trained.env_steps
    assert summary["sim_success_rate"] == 1.0 and summary["can_reached"]
    assert summary["can_final_distance_cm"] < 2.0 and summary["can_frames_sent"] > 0
    for key in ("video", "filmstrip", "can_log", "reward_curve"):
        assert Path(summary[key]).is_file() and Path(summary[key]).is_relative_to(tmp_path), key
