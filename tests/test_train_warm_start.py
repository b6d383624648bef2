"""`train --init-from`: a run that starts from a trained policy's weights (a fine-tune)."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
import torch

from policies.checkpoint import load_checkpoint
from reach_stack.errors import ReachError
from reach_stack.train import Trainer
from reach_stack.training.warm_start import FINE_TUNE_EPSILON_START


def _trainer(tiny_training, out, overrides=None, **changes):
    agent = {**tiny_training.agent, **(overrides or {})}
    return Trainer(tiny_training.config(**changes), out, agent_overrides=agent, runtime=tiny_training.runtime,
                   progress=False)


def test_a_fine_tune_starts_from_the_policys_weights_and_records_which_file(tiny_run, tiny_training, tmp_path):
    policy = tiny_run[0] / "checkpoints" / "latest.pt"
    trainer = _trainer(tiny_training, tmp_path / "tune", init_from=str(policy))
    try:
        start = load_checkpoint(policy).weights
        for name, value in trainer.agent.online.state_dict().items():
            assert torch.equal(value, start[name]), name
        assert trainer.agent_config.epsilon_start == FINE_TUNE_EPSILON_START
        trainer.run_training()
    finally:
        trainer.close()
    record = load_checkpoint(tmp_path / "tune" / "checkpoints" / "latest.pt").metadata.extra["init_from"]
    assert record == {"path": str(policy), "sha256": hashlib.sha256(policy.read_bytes()).hexdigest(),
                      "env_steps": 300}
    assert json.loads((tmp_path / "tune" / "config.json").read_text())["train"]["init_from"] == str(policy)


def test_a_resumed_fine_tune_keeps_its_record_and_an_explicit_epsilon_wins(tiny_run, tiny_training, tmp_path):
    policy = tiny_run[0] / "checkpoints" / "latest.pt"
    trainer = _trainer(tiny_training, tmp_path / "tune", {"epsilon_start": 0.5}, init_from=str(policy), steps=200)
    try:
        assert trainer.agent_config.epsilon_start == 0.5
        trainer.run_training()
    finally:
        trainer.close()
    resumed = Trainer(tiny_training.config(steps=300), tmp_path / "tune", resume=True,
                      runtime=tiny_training.runtime, progress=False)
    try:
        resumed.run_training()
    finally:
        resumed.close()
    meta = load_checkpoint(tmp_path / "tune" / "checkpoints" / "latest.pt").metadata
    assert meta.env_steps == 300
    assert meta.extra["init_from"]["path"] == str(policy)


@pytest.mark.parametrize("changes, differs", [({"targets": "random"}, "action_set"),
                                              ({"joint_input": True}, "observation"),
                                              ({"arch": "drl2"}, "network")])
def test_a_policy_that_does_not_fit_the_run_is_refused_before_the_folder_exists(tiny_run, tiny_training, tmp_path,
                                                                                changes, differs):
    policy = tiny_run[0] / "checkpoints" / "latest.pt"
    with pytest.raises(ReachError, match=rf"does not fit this run \({differs}: the policy has"):
        _trainer(tiny_training, tmp_path / "tune", init_from=str(policy), **changes)
    assert not (tmp_path / "tune").exists()


def test_a_policy_of_another_robot_is_refused_naming_both(tiny_run, tiny_training, tmp_path):
    other = tmp_path / "run"
    shutil.copytree(tiny_run[0], other)
    with pytest.raises(ReachError, match=r"robot: the policy has 'puma560', this run 'rv6sl'"):
        _trainer(tiny_training, tmp_path / "tune", init_from=str(other), robot="rv6sl")
    assert not (tmp_path / "tune").exists()
