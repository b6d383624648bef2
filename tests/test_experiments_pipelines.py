"""The other experiments' --quick pipelines end to end: networks, robots, sim-to-real, and their report."""

import dataclasses
import json

import pytest

from reach_stack.cli import main
from reach_stack.experiments.budgets import quick_budget

SMALL_BUDGET = quick_budget(150)
"""Two epochs and one evaluation: the budget of the jobs whose tests check the pipeline, not the budget."""


def _run(name, out, *extra):
    return main(["experiment", name, "--quick", "--out", str(out / name), "--json", *extra])


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """The quick networks sweep and the quick robots sweep of rv6sl, kept for the tests of this module (which
    report and copy them). Their fixed-target networks jobs and robots jobs train SMALL_BUDGET, for as long as
    the module's tests run (a report reads a result against the job the experiment defines); the random-target
    networks jobs keep the shipped quick budget: the networks test checks it."""
    import reach_stack.experiments.networks as networks
    import reach_stack.experiments.robots as robots
    from reach_stack.experiments.curves import budget_for

    out = tmp_path_factory.mktemp("pipelines")
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(networks.TASKS, "fixed", dataclasses.replace(networks.TASKS["fixed"], quick=SMALL_BUDGET))
        patch.setattr(robots, "budget_for", lambda quick: SMALL_BUDGET if quick else budget_for(quick))
        assert _run("networks", out) == 0
        assert _run("robots", out, "--robot", "rv6sl") == 0
        yield out


def test_networks_runs_both_networks_on_random_and_fixed_targets_and_keeps_their_reward_curves(results):
    payloads = [json.loads(p.read_text()) for p in (results / "networks").glob("jobs/**/result.json")]
    assert sorted((p["params"]["arch"], p["params"].get("targets", "random")) for p in payloads) == [
        ("drl1", "fixed"), ("drl1", "random"), ("drl2", "fixed"), ("drl2", "random")]
    fixed = [p for p in payloads if p["params"].get("targets") == "fixed"]
    assert {p["job"] for p in fixed} == {"puma560/fixed-target/drl1/s0", "puma560/fixed-target/drl2/s0"}
    # the random-target jobs keep the names and parameters their finished full-budget results were made with
    from reach_stack.experiments.curves import QUICK_BUDGET

    random = [p for p in payloads if p not in fixed]
    assert {p["job"] for p in random} == {"puma560/drl1/s0", "puma560/drl2/s0"}
    assert all(set(p["params"]) == {"robot", "arch", "seed", "budget"} for p in random)
    assert all(p["params"]["budget"] == QUICK_BUDGET.to_dict() for p in random)
    for p in payloads:
        curve = p["result"]["curve"]
        assert len(curve) == p["params"]["budget"]["steps"] // p["params"]["budget"]["epoch_steps"]
        assert p["result"]["wall_s"] > 0 and 0.0 <= p["result"]["last_eval"]["success_rate"] <= 1.0


def test_report_draws_the_curves_with_their_regenerate_command(results, tmp_path):
    assert main(["report", "--results", str(results), "--out", str(tmp_path)]) == 0
    report = (tmp_path / "report.md").read_text()
    for figure in ("networks.png", "networks-fixed-target.png", "robots.png"):
        assert (tmp_path / "figures" / figure).stat().st_size > 1000
        assert f"figures/{figure}" in report
    assert "puma560 DRL1" in report and "puma560 DRL2" in report and "| rv6sl |" in report
    assert "**Random targets.**" in report and "**The paper's fixed target.**" in report
    assert report.count("within one spread of each other") == 2  # one check per task
    assert "reach-stack experiment robots --robot rv6sl --seeds 1 --quick" in report


def test_two_results_folders_of_one_experiment_keep_separate_sections_and_raw_files(results, tmp_path):
    import shutil

    shutil.copytree(results / "robots", tmp_path / "runs" / "robots-rv6sl")
    assert main(["experiment", "robots", "--quick", "--robot", "puma560", "--json",
                 "--out", str(tmp_path / "runs" / "robots-puma560")]) == 0
    assert main(["report", "--results", str(tmp_path / "runs"), "--out", str(tmp_path / "docs")]) == 0
    report = (tmp_path / "docs" / "report.md").read_text()
    for name in ("robots-puma560", "robots-rv6sl"):
        raw = json.loads((tmp_path / "docs" / "results" / f"{name}.json").read_text())
        assert raw["manifest"]["options"]["robots"] == [name.split("-")[1]]
        assert f"`{name}`" in report and f"results/{name}.json" in report
        assert (tmp_path / "docs" / "figures" / name / "robots.png").stat().st_size > 1000
        assert f"figures/{name}/robots.png" in report


def test_a_report_of_quick_and_full_folders_says_which_sections_are_quick(results, tmp_path):
    import shutil

    shutil.copytree(results / "networks", tmp_path / "runs" / "networks")
    full = tmp_path / "runs" / "robots"
    shutil.copytree(results / "robots", full)
    manifest = json.loads((full / "manifest.json").read_text())
    manifest["options"]["quick"] = False  # stands in for a full-budget folder (too slow for a unit test)
    (full / "manifest.json").write_text(json.dumps(manifest))
    assert main(["report", "--results", str(tmp_path / "runs"), "--out", str(tmp_path / "docs")]) == 0
    report = (tmp_path / "docs" / "report.md").read_text()
    assert "PART QUICK MODE" in report and "(quick)" in report and "(full budget)" in report


def test_a_report_leaves_out_results_made_with_other_settings_and_says_so(results, tmp_path):
    import shutil

    folder = tmp_path / "runs" / "networks"
    shutil.copytree(results / "networks", folder)
    config_path = next(folder.glob("jobs/puma560/drl2/**/train/config.json"))
    config = json.loads(config_path.read_text())
    config["agent"]["gamma"] = 0.5  # as if trained under another preset
    config_path.write_text(json.dumps(config))
    assert main(["report", "--results", str(tmp_path / "runs"), "--out", str(tmp_path / "docs")]) == 0
    report = (tmp_path / "docs" / "report.md").read_text()
    assert "1 older results are left out" in report and "puma560/drl2/s0" in report
    raw = json.loads((tmp_path / "docs" / "results" / "networks.json").read_text())
    assert sorted(job["job"] for job in raw["jobs"]) == [
        "puma560/drl1/s0", "puma560/fixed-target/drl1/s0", "puma560/fixed-target/drl2/s0"]


def test_report_without_results_says_how_to_make_them(tmp_path, capsys):
    assert main(["report", "--results", str(tmp_path / "none"), "--out", str(tmp_path / "docs")]) == 1
    assert "reach-stack experiment NAME" in capsys.readouterr().err


DEPLOY_STEPS = 10
"""The step limit of the sim-to-real test's deployed episodes: each step moves the mock CAN arm in real time."""


@pytest.mark.slow
def test_sim_to_real_deploys_nominal_and_finetuned_policies_on_a_scaled_mock_can_arm(tmp_path, capsys, monkeypatch):
    import reach_stack.experiments.sim_to_real as sim_to_real

    # the pipeline, not the policies, is under test: a smaller nominal budget, shorter deployed episodes
    monkeypatch.setitem(sim_to_real.QUICK, "nominal", SMALL_BUDGET)
    import reach_stack.deploy as deploy_module

    deploy_env = deploy_module.deploy_env

    def deploy_env_of_few_steps(*args, **kwargs):
        env = deploy_env(*args, **kwargs)
        env.config = dataclasses.replace(env.config, max_steps=DEPLOY_STEPS)
        return env

    monkeypatch.setattr(deploy_module, "deploy_env", deploy_env_of_few_steps)  # the deployment path deploy() takes
    assert _run("sim-to-real", tmp_path, "--robot", "puma560") == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["jobs"]["done"] == 2  # the nominal run, then one level's transfer
    [row] = printed["summary"]["rows"]
    assert row["level"] == 1.1 and row["seeds"] == 1 and 0 < row["finetune_steps"]["mean"] <= row["finetune_budget"]
    assert 0.0 <= row["nominal_reached"] <= 1.0 and row["floor_fine_cm"] > 0.0
    assert abs(row["ik_fk_cm"] - 8.87) < 0.05  # the open-loop baseline beside it (sensitivity table, x1.10)
    transfer = json.loads(next((tmp_path / "sim-to-real").glob("jobs/puma560/x1.10/**/result.json")).read_text())
    for which in ("nominal_policy", "finetuned_policy"):
        episode = transfer["result"][which]
        assert len(episode["final_distance_cm"]) == 1 and not episode["ended_by"][0].startswith("fault")
    assert 0 < transfer["result"]["finetune"]["env_steps"] <= transfer["params"]["budget"]["steps"]
    floor_m = row["floor_fine_cm"] / 100  # the fine-tune asks for that level's floor, like the precise variant
    assert transfer["params"]["reward"] == "log-distance" and transfer["params"]["stop_at_success"] == 1.0
    assert transfer["params"]["success_threshold_m"] == pytest.approx(floor_m + 0.001, abs=1e-6)

    # a retrained nominal policy makes the transfers measured on the old one stale: they run again
    from policies.checkpoint import load_checkpoint, save_checkpoint

    nominal = tmp_path / "sim-to-real" / "jobs" / "puma560" / "nominal" / "s0" / "train" / "checkpoints" / "latest.pt"
    old = load_checkpoint(nominal)
    save_checkpoint(nominal, {k: v + 0.01 for k, v in old.weights.items()}, old.metadata)
    import torch

    deployed = []  # the mock-arm deployment was measured above; the rerun records what it deploys instead

    def deploy_recorded(checkpoint_path, *args, **kwargs):
        deployed.append(load_checkpoint(checkpoint_path).weights)
        return transfer["result"]["nominal_policy"]

    monkeypatch.setattr(sim_to_real, "deploy_on_mock", deploy_recorded)
    assert _run("sim-to-real", tmp_path, "--robot", "puma560") == 0
    again = json.loads(capsys.readouterr().out)
    assert again["jobs"]["skipped"] == 1 and again["jobs"]["done"] == 1  # nominal kept, transfer redone
    assert len(deployed) == 2  # the retrained nominal policy first, then its fine-tune
    assert all(torch.equal(deployed[0][k], v + 0.01) for k, v in old.weights.items())


def test_an_interrupted_training_job_is_not_recorded_as_finished_and_resumes(tmp_path, monkeypatch):
    import reach_stack.train as train_module
    from reach_stack.experiments.errors import JobInterruptedError
    from reach_stack.experiments.training import train_and_measure
    from reach_stack.runs import RunFolder

    budget = quick_budget(150)
    config = budget.train_config(robot="puma560", targets="fixed", seed=0)
    real_step = train_module.ReachEnv.step
    calls = {"n": 0}

    def step_then_ctrl_c(self, action):  # the user presses Ctrl-C during step 120
        calls["n"] += 1
        if calls["n"] == 120:
            raise KeyboardInterrupt
        return real_step(self, action)

    monkeypatch.setattr(train_module.ReachEnv, "step", step_then_ctrl_c)
    with pytest.raises(JobInterruptedError, match="resumes"):
        train_and_measure(config, budget.agent, budget.runtime, tmp_path)
    from policies.agent import DQNAgent
    from policies.checkpoint import load_training_state
    from policies.presets import AgentConfig
    from reach_stack.train import AUX_DIM

    run = RunFolder(tmp_path / "train")
    agent_config = AgentConfig(**run.read_config()["agent"])
    agent = DQNAgent(agent_config, 6, aux_dim=AUX_DIM if agent_config.aux_weight else 0, runtime=budget.runtime)
    saved = load_training_state(run.training_state, agent)
    assert 100 <= saved.env_steps < budget.steps  # Ctrl-C saved the run part-way
    monkeypatch.setattr(train_module.ReachEnv, "step", real_step)
    result = train_and_measure(config, budget.agent, budget.runtime, tmp_path)  # the rerun continues the saved run
    assert result["env_steps"] == budget.steps


def test_the_sim_to_real_table_counts_episodes_within_2_cm_and_the_fine_tune_steps_used(tmp_path):
    from reach_stack.experiments.sim_to_real import render, summarise

    def payload(seed: int, nominal_cm: list[float], tuned_cm: list[float], steps: int, faults: int = 0) -> dict:
        params = {"robot": "puma560", "level": 1.1, "seed": seed, "budget": {"steps": 10_000}}
        result = {"nominal_policy": {"final_distance_cm": nominal_cm},
                  "finetuned_policy": {"final_distance_cm": tuned_cm, "faults": [{"episode": 0}] * faults},
                  "finetune": {"env_steps": steps}}
        return {"params": params, "result": result}

    nominal = {"params": {"robot": "puma560", "seed": 0, "budget": {"steps": 40_000}}, "result": {}}
    summary = summarise([nominal, payload(0, [3.0, 1.0], [0.6, 0.6], 2000),
                         payload(1, [2.5, 2.5], [0.6, 2.4], 4000, faults=2)])
    (row,) = summary["rows"]
    assert row["seeds"] == 2 and row["nominal_reached"] == 0.25 and row["finetuned_reached"] == 0.75
    assert row["finetune_steps"]["mean"] == 3000 and row["finetune_budget"] == 10_000 and row["faults_rerun"] == 2
    assert 0.5 < row["floor_fine_cm"] < 0.6  # the sensitivity table's fine floor at x1.10
    table = render(summary, tmp_path, "reach-stack experiment sim-to-real")
    assert "share < 2 cm" in table and "| puma560 | 1.10 | 2 |" in table and "3000 ± 1000 (10000) | 2 |" in table
