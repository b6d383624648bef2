"""`reach-stack bench train`: a short run prints its figures and, without --out, leaves no run folder."""

import json
import tempfile

import pytest

from reach_stack.cli import main

SMALL = ["--steps", "150", "--threads", "1", "--set", "learning_starts=50", "--set", "batch_size=8",
         "--set", "replay_capacity=1000", "--heldout-episodes", "1", "--json"]


def test_a_bench_run_without_out_reports_its_figures_and_removes_its_temporary_folder(tmp_path, monkeypatch,
                                                                                      capsys):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert main(["bench", "train", "--task", "fixed", "--seeds", "3", "--joint-input", *SMALL]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    (run,) = summary["runs"]
    assert run["seed"] == 3 and run["run_dir"] is None and run["steps_per_s"] > 0
    assert run["reached_goal"] == (run["steps_to_goal"] is not None)
    assert not list(tmp_path.glob("reach-stack-bench-*")), "the temporary run folder (replay ~700 MB) must go"


def test_a_bench_run_with_out_keeps_the_run_folder_with_the_options_given(tmp_path, capsys):
    assert main(["bench", "train", "--task", "fixed", "--joint-input", "--out", str(tmp_path), *SMALL]) == 0
    (run,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["runs"]
    config = json.loads((tmp_path / "fixed-puma560-s0" / "config.json").read_text())
    assert run["run_dir"] == str(tmp_path / "fixed-puma560-s0")
    assert config["train"]["joint_input"] is True and config["runtime"]["requested"]["threads"] == 1


@pytest.mark.parametrize("flag", [["--steps", "0"], ["--seeds", "-1"], ["--threads", "0"]])
def test_bench_train_refuses_nonsense_numbers_naming_the_flag(flag, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "train", *flag])
    assert exc.value.code == 2
    assert f"argument {flag[0]}: must be" in capsys.readouterr().err
