"""A training job's run is checked against the settings it would train with now (not just its parameters)."""

import dataclasses
import json
import pickle
from pathlib import Path

import pytest

from policies import presets
from reach_stack.experiments import get_experiment, list_experiments
from reach_stack.experiments.budgets import PINNED_AGENT, quick_budget
from reach_stack.experiments.grid import SweepOptions
from reach_stack.experiments.sensitivity import kinematics_job
from reach_stack.experiments.training import TRAIN_DIR, is_current, stored_definition, train_and_measure
from reach_stack.runs import RunFolder

BUDGET = quick_budget(150)


@pytest.fixture()
def trained(tmp_path):
    """A finished quick training job folder and the config it was trained from."""
    config = BUDGET.train_config(robot="puma560", targets="fixed", seed=0)
    train_and_measure(config, BUDGET.agent, tmp_path)
    return config, tmp_path


def test_a_run_is_current_for_the_settings_it_was_trained_with(trained):
    config, run_dir = trained
    assert is_current(config, BUDGET.agent, run_dir)


def test_a_changed_preset_makes_a_run_with_the_same_parameters_stale(trained, monkeypatch):
    config, run_dir = trained
    fast = presets.get_preset("fast")
    monkeypatch.setitem(presets._PRESETS, "fast", dataclasses.replace(fast, gamma=fast.gamma / 2))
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
    fast = presets.get_preset("fast")
    monkeypatch.setitem(presets._PRESETS, "fast", dataclasses.replace(fast, gamma=0.5))
    train_and_measure(config, BUDGET.agent, run_dir)
    assert RunFolder(run_dir / TRAIN_DIR).read_config()["agent"]["gamma"] == 0.5
    assert is_current(config, BUDGET.agent, run_dir)


def test_a_run_made_before_fast_averaged_its_weights_stays_current_through_the_pin(tmp_path, monkeypatch):
    assert presets.get_preset("fast").ema_decay > 0 and PINNED_AGENT["ema_decay"] == 0.0
    config = BUDGET.train_config(robot="puma560", targets="fixed", seed=0)
    fast = presets.get_preset("fast")
    with monkeypatch.context() as before:  # the preset as it was when the experiments ran
        before.setitem(presets._PRESETS, "fast", dataclasses.replace(fast, ema_decay=0.0))
        train_and_measure(config, BUDGET.agent, tmp_path)
    assert "ema_decay" not in BUDGET.to_dict()["agent"]  # job parameters unchanged: results stay finished
    assert is_current(config, BUDGET.agent_overrides, tmp_path)
    assert not is_current(config, BUDGET.agent, tmp_path)  # without the pin the preset's average would apply


@pytest.mark.parametrize("name", list_experiments())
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
    Trainer(config, tmp_path / TRAIN_DIR, agent_overrides=dict(BUDGET.agent), progress=False).close()  # no state yet
    init = {k: torch.full_like(v, 0.5) for k, v in
            Trainer(config, tmp_path / "donor", agent_overrides=dict(BUDGET.agent), progress=False)
            .agent.online.state_dict().items()}
    started_with = {}

    def record_and_stop(self):
        started_with.update(self.agent.online.state_dict())
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "run_training", record_and_stop)
    with pytest.raises(KeyboardInterrupt):
        train_and_measure(config, BUDGET.agent, tmp_path, init_weights=init)
    assert all(torch.equal(started_with[k], init[k]) for k in init)
