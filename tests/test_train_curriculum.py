"""The success-threshold curriculum: tightens after successful epochs, never below its end, survives resume."""

import csv
import math

import pytest

from reach_stack.env import ReachEnv
from reach_stack.errors import ReachError
from reach_stack.train import CURRICULUM_FACTOR, TrainConfig, Trainer


def test_the_threshold_tightens_only_after_a_successful_epoch_and_stops_at_the_final_one() -> None:
    config = TrainConfig(success_threshold_m=0.02, success_threshold_final_m=0.005)
    assert config.next_threshold_m(0.02, 0.9) == pytest.approx(0.02 * CURRICULUM_FACTOR)
    assert config.next_threshold_m(0.02, 0.5) == 0.02
    assert config.next_threshold_m(0.02, math.nan) == 0.02  # no episode ended in the epoch
    assert config.next_threshold_m(0.0055, 1.0) == 0.005
    assert TrainConfig().next_threshold_m(0.02, 1.0) == 0.02  # no curriculum


@pytest.mark.parametrize("final", [0.0, -0.01, 0.05])
def test_a_final_threshold_outside_the_start_is_refused(final: float) -> None:
    with pytest.raises(ReachError, match="final success threshold"):
        TrainConfig(success_threshold_m=0.02, success_threshold_final_m=final)


def test_the_env_judges_success_by_the_threshold_it_was_given() -> None:
    env = ReachEnv(robot="puma560", targets="fixed")
    try:
        _, info = env.reset(seed=0)
        distance = info["distance_m"]
        env.set_success_threshold(distance * 2)
        assert env.step(0)[4]["success"] == (env.distance_m() < distance * 2)
        env.set_success_threshold(1e-6)
        assert not env.step(0)[4]["success"]
        with pytest.raises(ReachError, match="positive distance"):
            env.set_success_threshold(float("nan"))
    finally:
        env.close()


def _thresholds(path) -> list[float]:
    with path.open(newline="") as f:
        return [float(row["success_threshold_cm"]) for row in csv.DictReader(f)]


def test_a_run_tightens_its_threshold_and_a_resume_continues_from_the_stored_one(tiny_training, tmp_path):
    # a 2 m threshold: every episode succeeds at once, so every epoch tightens it (x0.8) towards 0.5 m; evaluated
    # at 100 and 150 (the stop), then at 200 and 300
    changes = {"success_threshold_m": 2.0, "success_threshold_final_m": 0.5, "eval_every_steps": 100}
    out = tmp_path / "run"
    trainer = Trainer(tiny_training.config(steps=150, **changes), out, agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime, progress=False)
    try:
        trainer.run_training()
        stopped_at = trainer.threshold_m
    finally:
        trainer.close()
    assert stopped_at < 2.0
    resumed = Trainer(tiny_training.config(steps=300, **changes), out, resume=True, progress=False)
    try:
        assert resumed.threshold_m == stopped_at and resumed.env.config.success_threshold_m == stopped_at
        resumed.run_training()
    finally:
        resumed.close()
    seen = _thresholds(out / "eval.csv")
    assert seen == sorted(seen, reverse=True) and seen[-1] < 100 * stopped_at
    assert min(seen) >= 50.0


def test_the_cli_refuses_a_curriculum_that_ends_above_its_start(tmp_path, capsys) -> None:
    from reach_stack.cli import main

    out = tmp_path / "run"
    assert main(["train", "--steps", "100", "--threshold-curriculum-cm", "5", "--out", str(out)]) == 1
    assert "final success threshold" in capsys.readouterr().err
    assert not out.exists()


def test_stop_at_success_waits_for_the_curriculums_final_threshold(tiny_training, tmp_path) -> None:
    # every evaluation (at 100 and 200) succeeds at these loose thresholds, but the final 0.5 m is 7 tightenings away
    changes = {"success_threshold_m": 2.0, "success_threshold_final_m": 0.5, "eval_every_steps": 100,
               "stop_at_success": 1.0}
    trainer = Trainer(tiny_training.config(steps=200, **changes), tmp_path / "run",
                      agent_overrides=tiny_training.agent, runtime=tiny_training.runtime, progress=False)
    try:
        result = trainer.run_training()
    finally:
        trainer.close()
    assert result.last_eval["success_rate"] == 1.0
    assert result.reached_goal_at_step is None and result.env_steps == 200


def test_the_partial_first_epoch_after_a_mid_epoch_resume_does_not_tighten_the_threshold(tiny_training, tmp_path):
    # every episode succeeds within 2 m, so each full epoch (50 steps) tightens the threshold x0.8
    changes = {"success_threshold_m": 2.0, "success_threshold_final_m": 0.5, "eval_every_steps": 50}
    out = tmp_path / "run"
    trainer = Trainer(tiny_training.config(steps=200, **changes), out, agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime, progress=False)
    real_step, calls = trainer.env.step, [0]

    def interrupt_at_126(action):
        calls[0] += 1
        if calls[0] == 126:
            raise KeyboardInterrupt
        return real_step(action)

    trainer.env.step = interrupt_at_126
    try:
        assert trainer.run_training().env_steps == 125  # saved mid-epoch, after the epochs at 50 and 100
        stopped_at = trainer.threshold_m
    finally:
        trainer.close()
    resumed = Trainer(tiny_training.config(steps=200, **changes), out, resume=True, progress=False)
    try:
        resumed.run_training()
    finally:
        resumed.close()
    with (out / "eval.csv").open(newline="") as f:
        by_step = {int(row["step"]): float(row["success_threshold_cm"]) for row in csv.DictReader(f)}
    assert by_step[150] == pytest.approx(100 * stopped_at)  # the 25-step epoch at 150 judged nothing
    assert by_step[200] == pytest.approx(100 * stopped_at * CURRICULUM_FACTOR)  # the next full one did
