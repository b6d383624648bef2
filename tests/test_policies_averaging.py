"""Checkpoint averaging: the mean of one run's checkpoints as one policy file, and what it refuses."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.averaging import AVERAGED_KEY, average_checkpoints
from policies.checkpoint import Checkpoint, CheckpointMetadata, checksum, load_checkpoint, save_checkpoint
from policies.errors import CheckpointError
from policies.networks import get_network
from policies.observation import Observation
from reach_stack.cli import main

META = CheckpointMetadata(robot="puma560", action_set="fine", n_actions=12, network="drl1", preset="fast",
                          env_steps=230_000, extra={"seed": 0, "best_success": 0.975, "success_threshold_m": 0.02})


def _checkpoint(seed: int, **changes) -> Checkpoint:
    torch.manual_seed(seed)
    meta = dataclasses.replace(META, **changes)
    return Checkpoint(weights=get_network(meta.network, meta.n_actions).state_dict(), metadata=meta)


def test_the_average_holds_the_mean_weights_and_names_its_sources():
    a, b = _checkpoint(0), _checkpoint(1, env_steps=300_000)
    mean = average_checkpoints([a, b])
    for name, weight in mean.weights.items():
        assert torch.allclose(weight, (a.weights[name] + b.weights[name]) / 2, atol=1e-7)
        assert weight.dtype == a.weights[name].dtype
    assert not torch.equal(mean.weights["trunk.0.weight"], a.weights["trunk.0.weight"])
    assert mean.metadata.env_steps == 300_000 and mean.metadata.robot == "puma560"
    assert mean.metadata.extra[AVERAGED_KEY] == [{"env_steps": 230_000, "checksum": checksum(a.weights)},
                                                 {"env_steps": 300_000, "checksum": checksum(b.weights)}]
    assert "best_success" not in mean.metadata.extra  # the best checkpoint's score is not the mean's
    assert mean.metadata.extra["success_threshold_m"] == 0.02  # what eval and deploy read stays


@pytest.mark.parametrize(("changes", "named"), [({"robot": "rv6sl"}, "robot: 'puma560' against 'rv6sl'"),
                                                 ({"action_set": "paper"}, "action_set"),
                                                 ({"link_scale": 1.05}, "link_scale"),
                                                 ({"extra": {**META.extra, "seed": 1}}, "seed: 0 against 1"),
                                                 ({"preset": "paper"}, "preset: 'fast' against 'paper'")])
def test_checkpoints_of_another_setup_or_run_are_refused_naming_what_differs(changes, named):
    with pytest.raises(CheckpointError, match=named):
        average_checkpoints([_checkpoint(0), _checkpoint(1, **changes)])


def test_checkpoints_of_one_threshold_curriculum_average_to_its_tightest_threshold():
    tighter = _checkpoint(1, extra={**META.extra, "success_threshold_m": 0.0055})
    mean = average_checkpoints([_checkpoint(0), tighter])
    assert mean.metadata.extra["success_threshold_m"] == 0.0055


def test_a_checkpoint_with_nan_weights_is_refused_naming_the_tensor():
    diverged = _checkpoint(1)
    diverged.weights["out.bias"][0] = float("nan")
    with pytest.raises(CheckpointError, match=r"checkpoint 2 has NaN/inf weights \('out.bias'\)"):
        average_checkpoints([_checkpoint(0), diverged])


def test_the_same_weights_twice_are_refused():
    with pytest.raises(CheckpointError, match="named twice"):
        average_checkpoints([_checkpoint(0), _checkpoint(0, env_steps=300_000)])


def test_another_network_or_a_single_checkpoint_is_refused():
    other = _checkpoint(1)
    other = Checkpoint(weights=get_network("drl2", 12).state_dict(), metadata=other.metadata)
    with pytest.raises(CheckpointError, match="other weights than the first .first difference"):
        average_checkpoints([_checkpoint(0), other])
    with pytest.raises(CheckpointError, match="at least two"):
        average_checkpoints([_checkpoint(0)])


def _saved(tmp_path: Path, *checkpoints: Checkpoint) -> list[str]:
    return [str(save_checkpoint(tmp_path / f"c{i}.pt", c.weights, c.metadata)) for i, c in enumerate(checkpoints)]


def test_cli_writes_an_averaged_policy_that_the_checkpoint_policy_loads(tmp_path, capsys):
    from reach_stack.policy_files import checkpoint_policy, load_policy

    paths = _saved(tmp_path, _checkpoint(0), _checkpoint(1), _checkpoint(2))
    out = tmp_path / "mean.pt"
    assert main(["average", *paths, "--out", str(out)]) == 0
    assert "the mean of 3 checkpoints" in capsys.readouterr().out
    loaded = load_policy(str(out), "puma560")
    assert len(loaded.metadata.extra[AVERAGED_KEY]) == 3
    action = checkpoint_policy(loaded).act(Observation(np.zeros((4, 84, 84), np.uint8)))
    assert 0 <= action < 12


def test_cli_keeps_an_existing_file_and_refuses_a_folder(tmp_path, capsys):
    paths = _saved(tmp_path, _checkpoint(0), _checkpoint(1))
    out = tmp_path / "mean.pt"
    out.write_bytes(b"keep me")
    assert main(["average", *paths, "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err and out.read_bytes() == b"keep me"
    assert main(["average", *paths, "--out", str(out), "--force"]) == 0
    assert load_checkpoint(out).metadata.extra[AVERAGED_KEY]
    assert main(["average", str(tmp_path), paths[0], "--out", str(tmp_path / "x.pt")]) == 1
    assert "is a folder; name the checkpoint files" in capsys.readouterr().err
