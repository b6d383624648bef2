"""`reach-stack bench profile`: the time split of a short training run."""

import json

from reach_stack.cli import main


def test_the_profile_splits_a_training_run_into_nested_stages(capsys) -> None:
    argv = ["bench", "profile", "--steps", "100", "--threads", "1", "--json",
            "--set", "learning_starts=50", "--set", "batch_size=8"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    stages = {row["stage"]: row for row in summary["stages"]}
    assert stages["updates"]["seconds"] > 0 and stages["render (pybullet TinyRenderer)"]["seconds"] > 0
    assert stages["render (pybullet TinyRenderer)"]["seconds"] <= stages["env step (render + kinematics + reward)"][
        "seconds"]
    parts = ("replay sampling", "loss (DrQ shift + forward passes)", "backward", "optimizer step (Adam)")
    assert sum(stages[p]["seconds"] for p in parts) <= stages["updates"]["seconds"] * 1.001
    assert all(0 <= row["share"] <= 1 for row in summary["stages"])


def test_the_profile_refuses_a_non_positive_step_count(capsys) -> None:
    import pytest

    with pytest.raises(SystemExit):
        main(["bench", "profile", "--steps", "0"])
    assert "positive integer" in capsys.readouterr().err
