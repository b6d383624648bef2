"""A training job's run is checked against the settings it would train with now (not just its parameters)."""

import dataclasses
import json
import pickle
import shutil
from pathlib import Path

import pytest

from policies import presets
from reach_stack.experiments import get_experiment, list_experiments
from reach_stack.experiments.budgets import EXPERIMENT_PRESET, quick_budget, stored_params
from reach_stack.experiments.curves import CURVE_CHECK, curve_job, curve_run
from reach_stack.experiments.grid import Job, SweepOptions, as_json, is_finished, job_dir, write_result
from reach_stack.experiments.sensitivity import kinematics_job
from reach_stack.experiments.training import (
    TRAIN_DIR,
    is_current,
    run_definition,
    stored_definition,
    train_and_measure,
)
from reach_stack.experiments.transfer import EXPERIMENT as TRANSFER
from reach_stack.runs import RunFolder

BUDGET = quick_budget(150)
CURVE_PARAMS = {"robot": "puma560", "arch": "drl1", "seed": 0, "targets": "fixed", "budget": BUDGET.to_dict()}


@pytest.fixture(scope="module")
def trained_once(tmp_path_factory):
    """(results folder, a finished quick curve job in it): trained once for this module's tests, which change
    their own copies (`trained`, `finished_curve_job`)."""
    root = tmp_path_factory.mktemp("curve-job")
    job = Job("puma560/fixed-target/drl1/s0", curve_job, CURVE_PARAMS, check=CURVE_CHECK, stored_params=stored_params)
    run_dir = job_dir(root, job)
    write_result(run_dir, job, curve_job(CURVE_PARAMS, run_dir, root / "jobs"), wall_s=1.0)
    return root, job


@pytest.fixture()
def trained(trained_once, tmp_path):
    """A finished quick training job folder (a copy of `trained_once`'s) and the config it was trained from."""
    root, job = trained_once
    config = BUDGET.train_config(robot="puma560", targets="fixed", seed=0)
    assert curve_run(job.params) == (config, BUDGET.agent_overrides, BUDGET.runtime)  # what the job trained
    shutil.copytree(job_dir(root, job) / TRAIN_DIR, tmp_path / TRAIN_DIR)
    return config, tmp_path


def test_a_run_is_current_for_the_settings_it_was_trained_with(trained):
    config, run_dir = trained
    assert is_current(config, BUDGET.agent, run_dir)


def test_a_run_is_checked_against_its_preset_values_not_only_its_name(trained, monkeypatch):
    config, run_dir = trained
    v1 = presets.get_preset(EXPERIMENT_PRESET)
    monkeypatch.setitem(presets._PRESETS, EXPERIMENT_PRESET, dataclasses.replace(v1, gamma=v1.gamma / 2))
    assert not is_current(config, BUDGET.agent, run_dir)


def test_a_changed_override_makes_a_run_stale(trained):
    config, run_dir = trained
    assert not is_current(config, {**BUDGET.agent, "lr": 1e-3}, run_dir)


def test_a_field_added_since_the_run_was_made_keeps_it_current_at_its_default(trained):
    config, run_dir = trained
    path = run_dir / TRAIN_DIR / "config.json"
    stored = json.loads(path.read_text())
    # a run of an older version: fields added since, at the values the run used
    del stored["train"]["joint_input"], stored["env"]["joint_input"], stored["train"]["success_threshold_final_m"]
    path.write_text(json.dumps(stored))
    assert stored_definition(run_dir / TRAIN_DIR) is not None
    assert is_current(config, BUDGET.agent, run_dir)


def test_a_missing_or_unreadable_run_folder_is_not_current(trained):
    config, run_dir = trained
    (run_dir / TRAIN_DIR / "config.json").write_text("{not json")
    assert not is_current(config, BUDGET.agent, run_dir)
    assert not is_current(config, BUDGET.agent, run_dir / "elsewhere")


def test_a_run_made_with_other_settings_is_trained_again_not_resumed(trained, monkeypatch):
    config, run_dir = trained
    v1 = presets.get_preset(EXPERIMENT_PRESET)
    monkeypatch.setitem(presets._PRESETS, EXPERIMENT_PRESET, dataclasses.replace(v1, gamma=0.5))
    train_and_measure(config, BUDGET.agent, BUDGET.runtime, run_dir)
    assert RunFolder(run_dir / TRAIN_DIR).read_config()["agent"]["gamma"] == 0.5
    assert is_current(config, BUDGET.agent, run_dir)


def test_an_experiment_run_is_defined_by_fast_v1_whatever_fast_is_now():
    assert EXPERIMENT_PRESET == "fast-v1" and presets.resolve_preset_name("fast") != "fast-v1"
    config = BUDGET.train_config(robot="puma560", targets="fixed", seed=0)
    definition = run_definition(config, BUDGET.agent_overrides)
    assert definition["train"]["preset"] == "fast-v1"
    assert (definition["agent"]["aux_weight"], definition["agent"]["ema_decay"]) == (0.0, 0.0)
    assert set(BUDGET.agent_overrides) & {"aux_weight", "ema_decay"} == set()  # the version carries them


TRAINING_EXPERIMENTS = [name for name in list_experiments() if name != TRANSFER.name]
"""The experiments whose jobs train (transfer deploys the shipped policy files and trains nothing)."""


@pytest.mark.parametrize("name", TRAINING_EXPERIMENTS)
def test_every_training_job_of_every_experiment_names_fast_v1(name):
    experiment = get_experiment(name)
    for quick in (True, False):
        jobs = [job for stage in experiment.stages(SweepOptions(experiment.default_robots, seeds=1, quick=quick))
                for job in stage if job.task is not kinematics_job]
        assert jobs and all(job.params["budget"]["preset"] == "fast-v1" for job in jobs)
        assert all(job.stored_params is stored_params for job in jobs)


def _store_as_before_versioning(train_dir: Path, **agent) -> None:
    """Rewrite a run's config.json as runs were stored before preset names were versioned: a bare
    "fast", no ema_decay field (it was not there), `agent` changes applied."""
    path = train_dir / "config.json"
    stored = json.loads(path.read_text())
    stored["train"]["preset"] = "fast"
    del stored["agent"]["ema_decay"]
    stored["agent"].update(agent)
    path.write_text(json.dumps(stored))


def test_a_run_stored_with_a_bare_fast_of_fast_v1_values_stays_current(trained):
    config, run_dir = trained
    _store_as_before_versioning(run_dir / TRAIN_DIR)
    assert stored_definition(run_dir / TRAIN_DIR)["train"]["preset"] == "fast-v1"
    assert is_current(config, BUDGET.agent, run_dir)


def test_a_run_stored_with_a_bare_fast_of_other_values_is_stale(trained):
    config, run_dir = trained
    _store_as_before_versioning(run_dir / TRAIN_DIR, aux_weight=1.0, ema_decay=0.9998)
    assert stored_definition(run_dir / TRAIN_DIR)["train"]["preset"] == "fast-v2"
    assert not is_current(config, BUDGET.agent, run_dir)


def _old_budget(budget: dict) -> dict:
    """A budget's job parameters as results stored them before budgets named their preset."""
    old = {k: v for k, v in budget.items() if k != "preset"}
    return {**old, "agent": {**budget["agent"], "aux_weight": 0.0}}


@pytest.fixture()
def finished_curve_job(trained_once, tmp_path):
    """(results folder, a finished quick curve job: a copy of `trained_once`'s) whose result and run folder are
    stored as before versioning."""
    root, job = trained_once
    shutil.copytree(root, tmp_path, dirs_exist_ok=True)
    run_dir = job_dir(tmp_path, job)
    assert is_finished(tmp_path, job)
    result = json.loads((run_dir / "result.json").read_text())
    result["params"]["budget"] = _old_budget(result["params"]["budget"])
    (run_dir / "result.json").write_text(json.dumps(result))
    _store_as_before_versioning(run_dir / TRAIN_DIR)
    return tmp_path, job


def test_a_result_stored_before_budgets_named_their_preset_stays_finished(finished_curve_job):
    root, job = finished_curve_job
    assert is_finished(root, job)
    assert not is_finished(root, dataclasses.replace(job, stored_params=None))  # the stored shape differs


def test_an_old_shape_result_with_other_settings_is_not_finished(finished_curve_job):
    root, job = finished_curve_job
    path = job_dir(root, job) / "result.json"
    result = json.loads(path.read_text())
    result["params"]["budget"]["agent"]["aux_weight"] = 1.0  # not fast-v1's value: an override that stays
    path.write_text(json.dumps(result))
    assert not is_finished(root, job)


RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "results"


@pytest.mark.parametrize("raw", ["networks", "robots", "sensitivity-puma560-s1", "sensitivity-rv6sl-s1",
                                 "sim-to-real-puma560-s1", "sim-to-real-rv6sl-s1"])
def test_every_committed_result_reads_as_its_job_now(raw):
    stored = json.loads((RESULTS / f"{raw}.json").read_text())
    experiment = get_experiment(stored["manifest"]["experiment"])
    jobs = {job.name: job for stage in experiment.stages(SweepOptions.from_dict(stored["manifest"]["options"]))
            for job in stage}
    assert stored["jobs"] and all(payload["job"] in jobs for payload in stored["jobs"])
    for payload in stored["jobs"]:
        job = jobs[payload["job"]]
        read = payload["params"] if job.stored_params is None else as_json(job.stored_params(payload["params"]))
        if "plant_camera" in job.params:  # deployed with the camera framed from the scaled arm: not current
            assert read != as_json(job.params) and "plant_camera" not in read, payload["job"]
            read = {**read, "plant_camera": job.params["plant_camera"]}
        assert read == as_json(job.params), payload["job"]


@pytest.mark.parametrize("name", TRAINING_EXPERIMENTS)
def test_every_training_job_of_every_experiment_checks_its_settings(name):
    experiment = get_experiment(name)
    jobs = [job for stage in experiment.stages(SweepOptions(experiment.default_robots, seeds=1, quick=True))
            for job in stage]
    training = [job for job in jobs if job.task is not kinematics_job]
    assert training and all(job.check is not None for job in training)
    restored = pickle.loads(pickle.dumps(training[0]))  # worker processes and Ray receive jobs pickled
    assert restored.check(restored.params, Path("no-such-run"), Path("no-such-jobs")) is False


def test_a_finetune_stopped_before_its_first_checkpoint_starts_again_from_its_init_weights(tmp_path, monkeypatch):
    import torch

    from reach_stack.train import Trainer

    config = BUDGET.train_config(robot="puma560", targets="fixed", seed=0)
    Trainer(config, tmp_path / TRAIN_DIR, agent_overrides=dict(BUDGET.agent), runtime=BUDGET.runtime,
            progress=False).close()  # no state yet
    init = {k: torch.full_like(v, 0.5) for k, v in
            Trainer(config, tmp_path / "donor", agent_overrides=dict(BUDGET.agent), runtime=BUDGET.runtime,
                    progress=False)
            .agent.online.state_dict().items()}
    started_with = {}

    def record_and_stop(self):
        started_with.update(self.agent.online.state_dict())
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "run_training", record_and_stop)
    with pytest.raises(KeyboardInterrupt):
        train_and_measure(config, BUDGET.agent, BUDGET.runtime, tmp_path, init_weights=init)
    assert all(torch.equal(started_with[k], init[k]) for k in init)
