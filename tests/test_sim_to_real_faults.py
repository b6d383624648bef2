"""Deployed sim-to-real episodes that a fault ends are run again on a fresh arm, never averaged in."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from hal.errors import HalError
from reach_stack.experiments import sim_to_real
from reach_stack.experiments.errors import DeploymentFaultError
from reach_stack.rollout import Episode

FAULT = "fault: settle() refused: the arm is in FAULT (feedback watchdog)"
NO_ARM = "open fails"  # in a script: opening the next arm raises (its motors do not answer in time)


class FakeEnv:
    def __init__(self, opened: list[FakeEnv]) -> None:
        self.closed = False
        opened.append(self)

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def deploy(monkeypatch):
    """deploy_on_mock scripted by `ended_by`: per attempt, how its episode ends, or NO_ARM when the arm
    opened for it does not come up."""
    opened: list[FakeEnv] = []

    def run(ended_by: list[str], episodes: int = 2, retries: int = 2) -> dict:
        script = list(ended_by)

        def fake_open(model, level, metadata, oracle_stop, camera):
            if script and script[0] == NO_ARM:
                script.pop(0)
                raise HalError("motor id(s) [1] did not answer within 0.5 s")
            return FakeEnv(opened)

        def fake_episode(env, policy, seed, target_m):
            assert not env.closed, "an episode ran on a closed arm"
            reason = script.pop(0)
            return Episode(0.5 if reason.startswith("fault") else 0.01, False, 3, 0.0, reason)

        monkeypatch.setattr(sim_to_real, "load_checkpoint", lambda path, expect: SimpleNamespace(metadata=None))
        monkeypatch.setattr(sim_to_real, "checkpoint_policy", lambda checkpoint, threads: None)
        monkeypatch.setattr(sim_to_real, "_mock_can_env", fake_open)
        monkeypatch.setattr(sim_to_real, "run_episode", fake_episode)
        return sim_to_real.deploy_on_mock("policy.pt", "puma560", 1.1, episodes, seed=0, retries=retries)

    return run, opened


def test_a_faulted_episode_is_run_again_on_a_fresh_arm_and_kept_out_of_the_errors(deploy):
    run, opened = deploy
    result = run(["step limit", FAULT, "reached"])
    assert result["final_distance_cm"] == [1.0, 1.0]  # the faulted attempt's 50 cm is not among them
    assert result["ended_by"] == ["step limit", "reached"]
    assert result["faults"] == [{"episode": 1, "ended_by": FAULT}]
    assert len(opened) == 2 and all(env.closed for env in opened)


def test_an_episode_that_keeps_faulting_fails_the_job_with_what_to_do(deploy):
    run, opened = deploy
    with pytest.raises(DeploymentFaultError, match="faulted 3 times.*quieter machine"):
        run([FAULT, FAULT, FAULT], episodes=1, retries=2)
    assert len(opened) == 3 and all(env.closed for env in opened)


def test_an_arm_that_does_not_come_up_after_a_fault_counts_as_one_more_fault(deploy):
    run, opened = deploy
    result = run([FAULT, NO_ARM, "reached", "reached"])
    assert result["ended_by"] == ["reached", "reached"]
    assert [f["ended_by"] for f in result["faults"]] == [
        FAULT, "fault: the mock arm did not come up: motor id(s) [1] did not answer within 0.5 s"]
    assert len(opened) == 2 and all(env.closed for env in opened)
