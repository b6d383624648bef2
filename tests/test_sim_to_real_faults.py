"""Deployed sim-to-real episodes that a fault ends are deployed again on a fresh arm (through `deploy`, the one
deployment path), never averaged in."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from hal.errors import HalError
from reach_stack.deploy import DeployResult
from reach_stack.experiments import sim_to_real
from reach_stack.experiments.errors import DeploymentFaultError
from reach_stack.rollout import Episode

FAULT = "fault: settle() refused: the arm is in FAULT (feedback watchdog)"
NO_ARM = "open fails"  # in a script: opening the next arm raises (its motors do not answer in time)


@pytest.fixture
def deploy(monkeypatch):
    """deploy_on_mock with `deploy` scripted by `ended_by`: per episode attempt, how it ends, or NO_ARM when the
    arm of a deployment does not come up. Returns the runner and the list of DeployRuns deployed."""
    runs: list = []

    def run(ended_by: list[str], episodes: int = 2, retries: int = 2) -> dict:
        script = list(ended_by)

        def fake_deploy(model, checkpoint, spec, plan, threads):
            assert spec.backend == "can" and spec.mock and spec.link_scale == 1.1 and threads == 1
            if script and script[0] == NO_ARM:
                script.pop(0)
                raise HalError("motor id(s) [1] did not answer within 0.5 s")
            runs.append(plan)
            episodes_run = []
            for _ in range(plan.episodes):  # deploy ends the run at a fault
                reason = script.pop(0)
                episodes_run.append(Episode(0.5 if reason.startswith("fault") else 0.01, False, 3, 0.0, reason))
                if reason.startswith("fault"):
                    break
            return DeployResult(episodes_run, "plain greedy")

        monkeypatch.setattr(sim_to_real, "load_checkpoint", lambda path, expect: SimpleNamespace(metadata=None))
        monkeypatch.setattr(sim_to_real, "deploy", fake_deploy)
        return sim_to_real.deploy_on_mock("policy.pt", "puma560", 1.1, episodes, seed=10, retries=retries)

    return run, runs


def test_a_faulted_episode_is_run_again_on_a_fresh_arm_and_kept_out_of_the_errors(deploy):
    run, runs = deploy
    result = run(["step limit", FAULT, "reached"])
    assert result["final_distance_cm"] == [1.0, 1.0]  # the faulted attempt's 50 cm is not among them
    assert result["ended_by"] == ["step limit", "reached"]
    assert result["faults"] == [{"episode": 1, "ended_by": FAULT}]
    # the second deployment starts at the faulted episode, with its own seed and target
    assert [r.episode_seeds for r in runs] == [(10, 11), (11,)]
    assert [len(r.episode_targets_m) for r in runs] == [2, 1] and all(r.targets == "fixed" for r in runs)


def test_an_episode_that_keeps_faulting_fails_the_job_with_what_to_do(deploy):
    run, runs = deploy
    with pytest.raises(DeploymentFaultError, match="faulted 3 times.*quieter machine"):
        run([FAULT, FAULT, FAULT], episodes=1, retries=2)
    assert len(runs) == 3


def test_an_arm_that_does_not_come_up_after_a_fault_counts_as_one_more_fault(deploy):
    run, runs = deploy
    result = run([FAULT, NO_ARM, "reached", "reached"])
    assert result["ended_by"] == ["reached", "reached"]
    assert [f["ended_by"] for f in result["faults"]] == [
        FAULT, "fault: the mock arm did not come up: motor id(s) [1] did not answer within 0.5 s"]
    assert len(runs) == 2


def test_deploy_on_mock_runs_the_episodes_it_is_given_on_a_scaled_mock_arm():
    import numpy as np

    from reach_stack.policy_files import pretrained_path
    from reach_stack.targets import TargetConfig, random_target
    from robots.catalogue import get_robot

    policy = pretrained_path("puma560")  # a policy with its own stop
    rng = np.random.default_rng(5)
    targets = [random_target(get_robot("puma560"), TargetConfig(), rng) for _ in range(2)]
    result = sim_to_real.deploy_on_mock(policy, "puma560", 1.1, 2, seed=0, targets=targets, seeds=[41, 42],
                                        oracle_stop=False)
    assert len(result["final_distance_cm"]) == len(result["ended_by"]) == 2 and result["faults"] == []
    assert all(d > 0 for d in result["final_distance_cm"])
    assert set(result["ended_by"]) <= {"stop", "step limit"}  # no oracle: the policy's stop or the limit


def test_a_deploy_run_wants_one_seed_and_one_target_per_episode():
    import numpy as np

    from reach_stack.deploy import DeployRun
    from reach_stack.errors import ReachError

    run = DeployRun(episodes=2, episode_seeds=(7, 9), episode_targets_m=(np.zeros(3), np.ones(3)))
    assert (run.episode_seed(1), run.episode_target_m(1).tolist()) == (9, [1.0, 1.0, 1.0])
    assert DeployRun(episodes=2, seed=5).episode_seed(1) == 6
    with pytest.raises(ReachError, match="episode_seeds has 1 entries for 2 episodes"):
        DeployRun(episodes=2, episode_seeds=(7,))
    with pytest.raises(ReachError, match="either as a first seed or one per episode"):
        DeployRun(episodes=1, seed=3, episode_seeds=(7,))
    with pytest.raises(ReachError, match="either once for every episode or one per episode"):
        DeployRun(episodes=1, target_m=np.zeros(3), episode_targets_m=(np.ones(3),))
