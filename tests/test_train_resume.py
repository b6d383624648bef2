"""Interrupted runs resume (Ctrl-C, SIGKILL); bad `reach-stack train` input fails clearly; NaN stops training."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from policies.checkpoint import load_checkpoint, load_replay
from policies.errors import NonFiniteError
from policies.runtime import RuntimeConfig
from reach_stack.cli import main
from reach_stack.errors import ReachError
from reach_stack.train import Trainer

REPO = Path(__file__).resolve().parents[1]


def _steps(path: Path) -> list[int]:
    with path.open(newline="") as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def _stored_env_steps(path: Path) -> int:
    """env_steps in a training-state file's metadata (read without building an agent)."""
    return int(torch.load(path, map_location="cpu", weights_only=True)["metadata"]["env_steps"])


class _Killed(BaseException):
    """Stands in for SIGKILL inside the process: nothing after it runs (no handler catches it)."""


def _fail_env_step_at(trainer: Trainer, step: int, exc: BaseException) -> None:
    """Make the trainer's env raise `exc` on its `step`-th call."""
    real_step, calls = trainer.env.step, [0]

    def step_or_fail(action):
        calls[0] += 1
        if calls[0] == step:
            raise exc
        return real_step(action)

    trainer.env.step = step_or_fail


def _resume(out: Path, tiny_training, steps: int = 300):
    trainer = Trainer(tiny_training.config(steps=steps), out, resume=True, progress=False)
    try:
        return trainer, trainer.run_training()
    finally:
        trainer.close()


@pytest.fixture(scope="module")
def interrupted_run(tmp_path_factory, tiny_training):
    """(run folder, its closed Trainer, its TrainResult) of a tiny run stopped by Ctrl-C at step 130 (saved
    there). A test resumes or alters a copy of the folder (`_interrupted_run`), never the folder itself."""
    out = tmp_path_factory.mktemp("interrupted") / "run"
    trainer = Trainer(tiny_training.config(), out, agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime, progress=False)
    _fail_env_step_at(trainer, 131, KeyboardInterrupt())
    try:
        result = trainer.run_training()
    finally:
        trainer.close()
    return out, trainer, result


def _copy_run(source: Path, out: Path) -> Path:
    """A copy at `out` of the run folder `source` (a shared fixture's, which no test alters)."""
    shutil.copytree(source, out)
    return out


def _interrupted_run(interrupted_run, out: Path) -> Trainer:
    """A copy at `out` of the run stopped by Ctrl-C at step 130 (saved there); returns its closed trainer."""
    source, trainer, _ = interrupted_run
    _copy_run(source, out)
    return trainer


def test_ctrl_c_saves_the_run_and_resume_finishes_it(interrupted_run, tiny_training, tmp_path):
    out = tmp_path / "run"
    _interrupted_run(interrupted_run, out)
    result = interrupted_run[2]
    assert result.interrupted and result.env_steps == 130
    assert _stored_env_steps(out / "state" / "training.pt") == 130  # saved at the interrupt, not at step 100
    assert load_checkpoint(out / "checkpoints" / "latest.pt").metadata.env_steps == 130
    assert [p.name for p in (out / "state").glob("replay*.npz")] == ["replay-130.npz"]  # older ones removed
    assert len(load_replay(out / "state" / "replay-130.npz")) == 130

    resumed, done = _resume(out, tiny_training)
    assert not done.interrupted and done.env_steps == 300
    assert resumed.agent_config.learning_starts == tiny_training.agent["learning_starts"]  # stored config reused
    assert _steps(out / "metrics.csv") == [50, 100, 150, 200, 250, 300]
    assert _steps(out / "eval.csv") == [150, 300]
    assert load_checkpoint(out / "checkpoints" / "latest.pt").metadata.env_steps == 300


def test_a_kill_after_the_replay_write_but_before_the_state_write_resumes_from_a_matching_pair(
        interrupted_run, tiny_training, tmp_path):
    out = tmp_path / "run"
    _interrupted_run(interrupted_run, out)
    # the next save got as far as its replay file when the process was killed (bytes that no load accepts)
    (out / "state" / "replay-260.npz").write_bytes(b"a newer replay than the training state")

    resumed = Trainer(tiny_training.config(steps=150), out, resume=True, progress=False)
    try:
        assert resumed.agent.env_steps == 130 and len(resumed.agent.replay) == 130  # the pair saved together
        assert resumed.run_training().env_steps == 150  # updating from the loaded buffer
    finally:
        resumed.close()
    assert [p.name for p in (out / "state").glob("replay*.npz")] == ["replay-150.npz"]  # its save removed the rest


def test_a_run_saved_before_replay_files_were_named_resumes_with_its_replay(interrupted_run, tiny_training, tmp_path):
    from reach_stack.train import REPLAY_KEY

    out = tmp_path / "run"
    trainer = _interrupted_run(interrupted_run, out)
    # rewrite the run as an older reach-stack saved it: state/replay.npz, a state that names no file
    (out / "state" / "replay-130.npz").rename(out / "state" / "replay.npz")
    assert REPLAY_KEY not in trainer._metadata().extra
    _restate(trainer, out)

    resumed = Trainer(tiny_training.config(steps=150), out, resume=True, progress=False)
    try:
        assert len(resumed.agent.replay) == 130
        assert resumed.run_training().env_steps == 150  # updating from the loaded buffer
    finally:
        resumed.close()
    assert [p.name for p in (out / "state").glob("replay*.npz")] == ["replay-150.npz"]  # replay.npz removed too


def _restate(trainer: Trainer, out: Path, **extra) -> None:
    """Rewrite the run's training state with `extra` in its metadata (as an older or altered file)."""
    from policies.checkpoint import save_training_state

    meta = trainer._metadata()
    save_training_state(out / "state" / "training.pt", trainer.agent,
                        type(meta)(**{**meta.to_dict(), "extra": {**meta.extra, **extra}}))


def test_a_state_whose_replay_file_is_gone_resumes_with_an_empty_buffer_and_says_so(interrupted_run, tiny_training,
                                                                                    tmp_path, caplog):
    out = tmp_path / "run"
    _interrupted_run(interrupted_run, out)
    (out / "state" / "replay-130.npz").unlink()
    resumed = Trainer(tiny_training.config(steps=300), out, resume=True, progress=False)
    try:
        assert resumed.agent.env_steps == 130 and len(resumed.agent.replay) == 0
        assert "replay-130.npz saved with the training state is missing" in caplog.text
        assert resumed.run_training().env_steps == 300
    finally:
        resumed.close()


def test_a_state_naming_a_replay_outside_its_folder_is_refused_with_what_to_do(interrupted_run, tiny_training,
                                                                              tmp_path):
    out = tmp_path / "run"
    trainer = _interrupted_run(interrupted_run, out)
    _restate(trainer, out, replay_file="../../elsewhere.npz")
    with pytest.raises(ReachError, match="not a replay file name.*delete the state folder"):
        Trainer(tiny_training.config(steps=300), out, resume=True, progress=False)


def test_a_failed_state_write_leaves_the_last_state_and_its_replay_and_no_other(tiny_training, tmp_path, monkeypatch):
    import reach_stack.train as train_module

    out = tmp_path / "run"
    trainer = Trainer(tiny_training.config(), out, agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime, progress=False)
    real_save, calls = train_module.save_training_state, [0]

    def save_or_fail(*args, **kwargs):
        calls[0] += 1
        if calls[0] == 2:  # the checkpoint after the first: the disk is full
            raise OSError(28, "No space left on device")
        return real_save(*args, **kwargs)

    monkeypatch.setattr(train_module, "save_training_state", save_or_fail)
    try:
        with pytest.raises(OSError, match="No space"):
            trainer.run_training()
    finally:
        trainer.close()
    first = _stored_env_steps(out / "state" / "training.pt")
    assert [p.name for p in (out / "state").glob("replay*.npz")] == [f"replay-{first}.npz"]


def test_a_run_saved_without_its_replay_resumes_refilling_the_buffer_before_it_updates(tiny_training, tmp_path):
    out = tmp_path / "run"
    trainer = Trainer(tiny_training.config(save_replay=False), out, agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime,
                      progress=False)
    real_update, calls = trainer.agent.update, [0]

    def update_or_interrupt():
        calls[0] += 1
        if calls[0] == 5:  # Ctrl-C inside an update: the update is still owed when the state is saved
            raise KeyboardInterrupt
        return real_update()

    trainer.agent.update = update_or_interrupt
    try:
        result = trainer.run_training()
    finally:
        trainer.close()
    assert result.interrupted and not list((out / "state").glob("replay*.npz"))
    stored = torch.load(out / "state" / "training.pt", map_location="cpu", weights_only=True)
    assert stored["state"]["counters"]["owed_updates"] > 0
    updates_before = stored["state"]["counters"]["updates"]

    total = 200
    resumed, done = _resume(out, tiny_training, steps=total)  # an empty buffer: the owed update has nothing to sample
    assert not done.interrupted and done.env_steps == total
    cfg = resumed.agent_config
    refill = max(cfg.learning_starts, cfg.batch_size)
    updates_after_resume = resumed.agent.updates - updates_before
    most = (total - result.env_steps - refill + 1) // cfg.train_freq * cfg.gradient_steps + 1
    assert 0 < updates_after_resume <= most


def test_a_run_that_stopped_at_its_goal_trains_no_further_when_resumed(tiny_training, tmp_path):
    out = tmp_path / "run"
    goal = {"stop_at_success": 1.0, "success_threshold_m": 2.0}  # 2 m: the first evaluation succeeds
    result, _ = tiny_training.train(out, **goal)
    assert result.reached_goal_at_step == 150 and result.env_steps == 150
    rows_before = (out / "metrics.csv").read_text(), (out / "eval.csv").read_text()

    trainer = Trainer(tiny_training.config(steps=300, **goal), out, resume=True, progress=False)
    try:
        again = trainer.run_training()
    finally:
        trainer.close()
    assert again.reached_goal_at_step == 150 and again.env_steps == 150
    assert again.last_eval["success_rate"] == 1.0
    assert ((out / "metrics.csv").read_text(), (out / "eval.csv").read_text()) == rows_before


def test_a_run_that_has_not_met_its_goal_keeps_training_when_resumed(tiny_training, tmp_path):
    out = tmp_path / "run"
    goal = {"stop_at_success": 1.0, "success_threshold_m": 1e-9}  # 1 nm: never met
    result, _ = tiny_training.train(out, steps=150, **goal)
    assert result.reached_goal_at_step is None and result.env_steps == 150

    trainer = Trainer(tiny_training.config(steps=200, **goal), out, resume=True, progress=False)
    try:
        again = trainer.run_training()
    finally:
        trainer.close()
    assert again.reached_goal_at_step is None and again.env_steps == 200
    assert _steps(out / "eval.csv") == [150, 200]


def test_a_killed_run_resumes_from_its_last_checkpoint_dropping_later_rows(tiny_training, tmp_path):
    out = tmp_path / "run"
    trainer = Trainer(tiny_training.config(), out, agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime, progress=False)
    _fail_env_step_at(trainer, 171, _Killed())
    with pytest.raises(_Killed):
        trainer.run_training()
    trainer.close()
    assert _stored_env_steps(out / "state" / "training.pt") == 100
    assert _steps(out / "metrics.csv") == [50, 100, 150]  # the row at 150 is past the checkpoint

    resumed, done = _resume(out, tiny_training, steps=200)
    assert done.env_steps == 200
    assert _steps(out / "metrics.csv") == [50, 100, 150, 200]  # 150 once: the stale row was dropped
    assert _steps(out / "eval.csv") == [150, 200]


def _train_argv(out: Path, steps: int, *extra: str) -> list[str]:
    return ["train", "--robot", "puma560", "--targets", "fixed", "--steps", str(steps), "--checkpoint-every", "100",
            "--eval-every", "200", "--eval-episodes", "1", "--threads", "1", "--set", "learning_starts=50",
            "--set", "batch_size=8", "--set", "replay_capacity=2000", "--set", "epsilon_decay_steps=200",
            "--heldout-episodes", "0", "--out", str(out), "--no-progress", "--json", *extra]


def test_sigkill_after_the_first_checkpoint_then_resume_via_cli(tmp_path, capsys):
    out = tmp_path / "run"
    latest = out / "checkpoints" / "latest.pt"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "reach_stack.cli", *_train_argv(out, 400)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not latest.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert latest.exists() and proc.poll() is None, "the run ended (or stalled) before its first checkpoint"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    # whatever the moment of the kill, every file on disk is whole (atomic writes)
    checkpoint_steps = load_checkpoint(latest, expect={"robot": "puma560"}).metadata.env_steps
    state_steps = _stored_env_steps(out / "state" / "training.pt")
    assert checkpoint_steps % 100 == 0 and state_steps % 100 == 0 and 100 <= checkpoint_steps < 400
    assert len(load_replay(out / "state" / f"replay-{state_steps}.npz")) == state_steps  # saved as a set

    # the command a user types: no --steps, so the run keeps its own total (400, not the default 30000)
    assert main(["train", "--out", str(out), "--resume", "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["env_steps"] == 400 and not summary["interrupted"]
    assert _steps(out / "eval.csv") == [200, 400]
    assert load_checkpoint(latest).metadata.env_steps == 400


def test_a_resume_may_choose_another_update_variant_and_train_says_which_once(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(_train_argv(out, 100)) == 0
    first = capsys.readouterr()
    assert first.err.count("updates: ") == 1 and "updates: " not in first.out  # --json keeps stdout JSON
    assert main(["train", "--out", str(out), "--resume", "--steps", "200", "--precision", "fp32",
                 "--memory-format", "nchw", "--no-progress", "--json"]) == 0
    assert capsys.readouterr().err.count("updates: NCHW float32") == 1
    config = json.loads((out / "config.json").read_text())
    # the run's threads kept, the fields this start gives taken
    assert config["runtime"]["requested"] == {"threads": 1, "precision": "fp32", "memory_format": "nchw"}
    assert config["runtime"]["updates"]["variant"] == "nchw-fp32" and config["runtime"]["updates"]["source"] == "given"


def test_a_cli_resume_with_steps_extends_the_run_and_without_keeps_its_total(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(_train_argv(out, 100)) == 0
    assert main(["train", "--out", str(out), "--resume", "--no-progress", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["env_steps"] == 100  # done: nothing to add
    assert main(["train", "--out", str(out), "--resume", "--steps", "200", "--no-progress", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["env_steps"] == 200
    assert _steps(out / "eval.csv") == [100, 200]  # at the first run's last step, then every 200
    assert json.loads((out / "config.json").read_text())["train"]["steps"] == 200  # the next resume keeps it


def test_nan_loss_stops_training_naming_the_last_good_checkpoint(tiny_training, tmp_path):
    out = tmp_path / "run"
    trainer = Trainer(tiny_training.config(), out, agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime, progress=False)
    real_update = trainer.agent.update

    def update_until_nan():
        if trainer.agent.env_steps > 120:
            raise NonFiniteError("non-finite loss (nan) at update 99; training stopped")
        return real_update()

    trainer.agent.update = update_until_nan
    try:
        with pytest.raises(ReachError) as err:
            trainer.run_training()
    finally:
        trainer.close()
    message = str(err.value)
    assert "non-finite loss" in message and str(out / "checkpoints" / "latest.pt") in message
    kept = load_checkpoint(out / "checkpoints" / "latest.pt")  # intact, from before the NaN
    assert kept.metadata.env_steps == 100
    assert all(torch.isfinite(w).all() for w in kept.weights.values())


def test_nan_before_any_checkpoint_says_none_was_saved(tiny_training, tmp_path):
    trainer = Trainer(tiny_training.config(), tmp_path / "run", agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime,
                      progress=False)

    def nan_update():
        raise NonFiniteError("non-finite loss (nan) at update 0; training stopped")

    trainer.agent.update = nan_update
    try:
        with pytest.raises(ReachError, match="no checkpoint had been saved yet"):
            trainer.run_training()
    finally:
        trainer.close()


# -- bad input ---------------------------------------------------------------------------------------

def test_existing_run_folder_without_resume_is_refused(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not empty")
    assert main(_train_argv(tmp_path, 100)) == 1
    err = capsys.readouterr().err
    assert "already exists and is not empty" in err and "--resume" in err


def test_resume_of_a_folder_without_a_run_is_refused(tmp_path, capsys):
    assert main(_train_argv(tmp_path / "empty", 100, "--resume")) == 1
    assert "cannot resume" in capsys.readouterr().err


@pytest.mark.parametrize("steps", ["0", "-5", "ten"])
def test_steps_must_be_a_positive_integer(tmp_path, capsys, steps):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--steps", steps, "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert "positive integer" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("option", "value", "listed"), [
    ("--robot", "puma999", ["puma560", "rv6sl"]),
    ("--arch", "drl9", ["drl1", "drl2"]),
    ("--preset", "turbo", ["fast", "paper"]),
    ("--targets", "everywhere", ["fixed", "lattice", "random"]),
])
def test_unknown_names_are_refused_listing_the_valid_ones(tmp_path, capsys, option, value, listed):
    out = tmp_path / "run"
    assert main(["train", option, value, "--steps", "10", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert value in err and all(name in err for name in listed), err
    assert not out.exists()  # refused before the run folder was made


def test_a_resume_applies_new_torch_threads_and_names_the_agent_settings_it_ignores(tiny_run, tiny_training, tmp_path,
                                                                                 caplog):
    import logging

    out = _copy_run(tiny_run[0], tmp_path / "run")  # a finished default tiny run: 300 steps
    with caplog.at_level(logging.WARNING, logger="reach_stack.train"):
        # every runtime field given, so this start times no trial of update variants for 2 threads
        trainer = Trainer(tiny_training.config(steps=350), out, resume=True, progress=False,
                          agent_overrides={"lr": 1e-3},
                          runtime=RuntimeConfig(threads=2, precision="fp32", memory_format="nchw"))
    try:
        # does not change what is learned: applied, to the run's runtime and to torch (other tests train
        # resumed runs; 2 torch threads train slowly on a loaded 2-core machine)
        assert trainer.runtime.threads == 2 and torch.get_num_threads() == 2
        assert trainer.runtime.memory_format == "nchw" and trainer.agent.tuning.source == "given"
        assert trainer.agent_config.lr == 2.5e-4  # would: the stored one is kept ...
        assert "ignoring {'lr': 0.001}" in caplog.text and "'lr': 0.00025" in caplog.text  # ... and said so
        assert trainer.agent.env_steps == 300  # the resumed state
    finally:
        trainer.close()
        torch.set_num_threads(1)  # as the tiny runs train


def test_a_run_records_the_version_its_preset_alias_named(tiny_training, tmp_path):
    from policies.presets import resolve_preset_name

    out = tmp_path / "run"
    tiny_training.train(out, steps=50, preset="fast")
    stored = json.loads((out / "config.json").read_text())
    assert stored["train"]["preset"] == resolve_preset_name("fast") == "fast-v2"
    assert load_checkpoint(out / "checkpoints" / "latest.pt").metadata.preset == "fast-v2"


@pytest.mark.parametrize(("agent", "version"), [({"aux_weight": 0.0}, "fast-v1"),
                                                ({"aux_weight": 1.0, "ema_decay": 0.9998}, "fast-v2")])
def test_a_resumed_run_stored_with_a_bare_fast_keeps_the_version_its_settings_match(tiny_training, tmp_path,
                                                                                    agent, version):
    out = tmp_path / "run"
    tiny_training.train(out, steps=100, preset=version)
    path = out / "config.json"
    stored = json.loads(path.read_text())
    stored["train"]["preset"] = "fast"  # as runs were stored before preset names were versioned
    if version == "fast-v1":
        del stored["agent"]["ema_decay"]  # not a field then: the run had none
    stored["agent"].update(agent)
    path.write_text(json.dumps(stored))
    trainer = Trainer(tiny_training.config(steps=150, preset="fast"), out, resume=True, progress=False)
    try:
        assert trainer.config.preset == version
        assert (trainer.agent_config.aux_weight, trainer.agent_config.ema_decay) == (
            agent["aux_weight"], agent.get("ema_decay", 0.0))
        assert trainer.run_training().env_steps == 150
    finally:
        trainer.close()
    assert load_checkpoint(out / "checkpoints" / "latest.pt").metadata.preset == version
    assert json.loads(path.read_text())["train"]["preset"] == "fast"  # the stored record is not rewritten


def test_a_training_state_of_another_setup_names_the_fields_that_differ(tiny_run, tiny_training, tmp_path):
    import dataclasses

    from policies.agent import DQNAgent
    from policies.checkpoint import load_training_state
    from policies.errors import PolicyError

    out = _copy_run(tiny_run[0], tmp_path / "run")  # a finished default tiny run: 300 steps
    trainer = Trainer(tiny_training.config(steps=300), out, resume=True, progress=False)
    try:
        # every runtime field given: this agent times no trial of update variants for its batch size
        other = DQNAgent(dataclasses.replace(trainer.agent_config, gamma=0.5, batch_size=16), trainer.agent.n_actions,
                         aux_dim=trainer.agent.aux_dim,
                         runtime=RuntimeConfig(threads=1, precision="fp32", memory_format="nchw"))
        with pytest.raises(PolicyError, match=r"batch_size saved 8, here 16, gamma saved 0.9, here 0.5"):
            load_training_state(out / "state" / "training.pt", other)
    finally:
        trainer.close()


def test_a_bad_agent_setting_is_refused_before_the_run_folder_is_made(tiny_training, tmp_path):
    from policies.errors import ConfigError

    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="lr"):
        Trainer(tiny_training.config(), out, agent_overrides={**tiny_training.agent, "lr": 0.0},
                runtime=tiny_training.runtime, progress=False)
    assert not out.exists()
    with pytest.raises(ReachError, match="--arch"):
        Trainer(tiny_training.config(), out, agent_overrides={"network": "drl2"}, progress=False)
    assert not out.exists()
    assert tiny_training.train(out, steps=50)[0].env_steps == 50  # the same folder is then free for the run


def test_a_crash_before_the_first_save_leaves_no_old_rows_after_the_resume(tiny_training, tmp_path):
    out = tmp_path / "run"
    config = tiny_training.config(checkpoint_every_steps=1000, eval_every_steps=100)
    trainer = Trainer(config, out, agent_overrides=tiny_training.agent, runtime=tiny_training.runtime, progress=False)
    _fail_env_step_at(trainer, 121, _Killed())
    with pytest.raises(_Killed):
        trainer.run_training()
    trainer.close()
    assert _steps(out / "eval.csv") == [100] and not (out / "state" / "training.pt").exists()
    assert _steps(out / "metrics.csv") == [50, 100]
    resumed = Trainer(tiny_training.config(steps=150, checkpoint_every_steps=1000, eval_every_steps=100), out,
                      resume=True, progress=False)
    try:
        resumed.run_training()
    finally:
        resumed.close()
    assert _steps(out / "eval.csv") == [100, 150]  # from step 0 again, not 100, 100, 150
    assert _steps(out / "metrics.csv") == [50, 100, 150]  # not 50, 100, 50, 100, 150


def test_a_resume_to_fewer_steps_than_done_is_refused_and_keeps_the_stored_total(tiny_run, tiny_training, tmp_path):
    out = _copy_run(tiny_run[0], tmp_path / "run")  # a finished default tiny run: 300 steps
    with pytest.raises(ReachError, match="has 300 env steps already: --steps must be at least 300"):
        Trainer(tiny_training.config(steps=100), out, resume=True, progress=False)
    assert json.loads((out / "config.json").read_text())["train"]["steps"] == 300


def _best_with(out: Path, env_steps: int, best_success: float, **extra) -> None:
    """Rewrite best.pt as if it had been saved at `env_steps` with `best_success` (and `extra` metadata)."""
    import dataclasses

    from policies.checkpoint import save_checkpoint

    best = load_checkpoint(out / "checkpoints" / "best.pt")
    save_checkpoint(out / "checkpoints" / "best.pt", best.weights, dataclasses.replace(
        best.metadata, env_steps=env_steps, extra={**best.metadata.extra, "best_success": best_success, **extra}))


def test_a_best_policy_saved_after_the_resumed_state_stays_the_bar(tiny_run, tiny_training, tmp_path):
    out = _copy_run(tiny_run[0], tmp_path / "run")  # a finished default tiny run
    state_steps = _stored_env_steps(out / "state" / "training.pt")
    _best_with(out, state_steps + 50, 1.5)  # an evaluation between the last save and a SIGKILL
    trainer = Trainer(tiny_training.config(steps=state_steps + 150), out, resume=True, progress=False)
    try:
        assert trainer.best_success == 1.5 and not trainer._beats_best(1.0)
        trainer.run_training()
    finally:
        trainer.close()
    # no success rate beats 1.5: the newer best.pt was not replaced by a policy judged against an older bar
    assert load_checkpoint(out / "checkpoints" / "best.pt").metadata.env_steps == state_steps + 50


def test_a_best_policy_older_than_the_resumed_state_does_not_set_the_bar(tiny_run, tiny_training, tmp_path):
    out = _copy_run(tiny_run[0], tmp_path / "run")  # a finished default tiny run
    state = torch.load(out / "state" / "training.pt", map_location="cpu", weights_only=True)["metadata"]
    _best_with(out, state["env_steps"] - 50, 1.5)
    trainer = Trainer(tiny_training.config(steps=state["env_steps"] + 150), out, resume=True, progress=False)
    try:
        assert trainer.best_success == state["extra"]["best_success"]
    finally:
        trainer.close()


def test_a_newer_best_policy_judged_at_a_tighter_threshold_is_kept_at_the_looser_one(tiny_run, tiny_training, tmp_path):
    out = _copy_run(tiny_run[0], tmp_path / "run")  # a finished default tiny run
    state_steps = _stored_env_steps(out / "state" / "training.pt")
    _best_with(out, state_steps + 50, 0.0, success_threshold_m=0.01)  # judged at 1 cm; the state is at 2 cm
    trainer = Trainer(tiny_training.config(steps=state_steps + 150), out, resume=True, progress=False)
    try:
        assert trainer.threshold_m == 0.02
        assert not trainer._beats_best(1.0)  # not even a perfect score at 2 cm replaces it
        trainer._set_threshold(0.01)  # once the run is at its threshold, the usual bar applies
        assert trainer._beats_best(1.0)
    finally:
        trainer.close()
