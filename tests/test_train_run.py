"""A training run's folder: config, metrics, evaluations, checkpoints, plot; same seed -> same run."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
import torch

from policies.checkpoint import load_checkpoint

# wall-clock columns differ between otherwise identical runs
TIMING_FIELDS = {"wall_s", "steps_per_s", "train_wall_s"}


def _rows(path):
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_config_json_holds_resolved_train_agent_and_env_sections(tiny_run, tiny_training):
    run_dir, _, _ = tiny_run
    config = json.loads((run_dir / "config.json").read_text())
    assert {"train", "agent", "env"} <= set(config)
    assert config["train"]["steps"] == 300 and config["train"]["targets"] == "fixed"
    for key, value in tiny_training.agent.items():
        assert config["agent"][key] == value, key
    assert config["env"]["action_set"] == "paper+stop"  # 'auto' resolved for fixed targets, with the stop
    assert config["env"]["targets"] == "fixed"


def test_config_json_records_the_update_variant_chosen_for_this_cpu_and_why(tiny_run):
    from policies.cpu import probe_cpu

    run_dir, _, _ = tiny_run
    config = json.loads((run_dir / "config.json").read_text())
    assert {"num_threads", "bf16_autocast", "channels_last"} & set(config["agent"]) == set()  # not hyper-parameters
    assert config["runtime"]["requested"] == {"threads": 1, "precision": None, "memory_format": None}  # left to the CPU
    chosen = config["runtime"]["updates"]
    assert chosen["threads"] == 1  # the tiny runs' threads
    assert config["runtime"]["chosen"] == {"threads": 1, "precision": "bf16" if chosen["bf16"] else "fp32",
                                           "memory_format": "channels_last" if chosen["channels_last"] else "nchw"}
    assert chosen["variant"] in ("cl-fp32", "nchw-fp32", "cl-bf16", "nchw-bf16") and chosen["reasons"]
    assert chosen["cpu"]["model"] == probe_cpu().model and chosen["cpu"]["capability"] == probe_cpu().capability
    if probe_cpu().native_bf16 is False:
        assert not chosen["bf16"] and any("emulated" in r for r in chosen["reasons"])


def test_metrics_csv_has_one_row_per_epoch_and_eval_csv_one_per_evaluation(tiny_run):
    run_dir, _, _ = tiny_run
    metrics = _rows(run_dir / "metrics.csv")
    assert [int(r["step"]) for r in metrics] == list(range(50, 301, 50))
    assert [int(r["epoch"]) for r in metrics] == list(range(1, 7))
    assert all(np.isfinite(float(r["avg_reward_per_step"])) for r in metrics)
    assert int(metrics[-1]["updates"]) > 0, "the tiny agent never updated: the overrides did not apply"
    assert np.isfinite(float(metrics[-1]["loss"]))
    evals = _rows(run_dir / "eval.csv")
    assert [int(r["step"]) for r in evals] == [150, 300]
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in evals)
    # the same policy behind the revisit guard, on the same episodes
    assert all(0.0 <= float(r["guarded_success_rate"]) <= 1.0 for r in evals)
    assert all(float(r["guarded_final_distance_cm_mean"]) >= 0.0 for r in evals)


def test_latest_and_best_checkpoints_load_with_the_run_metadata(tiny_run):
    run_dir, result, _ = tiny_run
    latest = load_checkpoint(run_dir / "checkpoints" / "latest.pt",
                             expect={"robot": "puma560", "action_set": "paper+stop", "network": "drl1"})
    meta = latest.metadata
    assert (meta.preset, meta.n_actions, meta.env_steps) == ("fast-v2", 7, 300)  # the version `fast` named
    assert meta.env_steps == result.env_steps
    best = load_checkpoint(run_dir / "checkpoints" / "best.pt", expect={"robot": "puma560"})
    assert best.metadata.env_steps in (150, 300)  # saved at the evaluation that set the best success
    net = latest.build_network()
    q = net(torch.zeros(1, 4, 84, 84, dtype=torch.uint8))
    assert q.shape == (1, 7)  # the paper's 6 moves and the stop


def test_reward_curve_png_and_eval_summary_are_written(tiny_run):
    run_dir, result, _ = tiny_run
    image = cv2.imread(str(run_dir / "reward_curve.png"))
    assert image is not None and image.shape[0] > 100 and image.shape[1] > 100
    summary = json.loads((run_dir / "eval_summary.json").read_text())
    assert summary["env_steps"] == 300
    last_eval = _rows(run_dir / "eval.csv")[-1]
    assert summary["success_rate"] == pytest.approx(float(last_eval["success_rate"]))
    assert summary["final_distance_cm_mean"] == pytest.approx(float(last_eval["final_distance_cm_mean"]))
    assert summary == {**result.last_eval, **{k: summary[k] for k in ("env_steps", "wall_s", "train_wall_s")}}


def test_reported_wall_times_do_not_exceed_the_measured_time(tiny_run):
    """save() keeps the wall offset as it is mid-run: each checkpoint must not add the elapsed time again."""
    run_dir, result, measured_s = tiny_run
    assert result.wall_s <= measured_s
    assert json.loads((run_dir / "eval_summary.json").read_text())["wall_s"] <= measured_s
    walls = [float(r["wall_s"]) for r in _rows(run_dir / "metrics.csv")]
    assert walls == sorted(walls) and walls[-1] <= measured_s
    assert 0.0 < result.train_wall_s <= result.wall_s


def test_same_seed_reproduces_every_non_timing_metric(tiny_run, tiny_training, tmp_path):
    run_dir, _, _ = tiny_run
    tiny_training.train(tmp_path / "again")
    for name in ("metrics.csv", "eval.csv"):
        first, second = _rows(run_dir / name), _rows(tmp_path / "again" / name)
        strip = [[{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows] for rows in (first, second)]
        assert strip[0] == strip[1], name


def test_another_seed_gives_another_run(tiny_run, tiny_training, tmp_path):
    """The reproducibility test above would pass vacuously if the seed did not reach the run."""
    run_dir, _, _ = tiny_run
    from reach_stack.train import Trainer

    trainer = Trainer(tiny_training.config(seed=1, steps=100, eval_every_steps=100),
                      tmp_path / "seed1", agent_overrides=tiny_training.agent, runtime=tiny_training.runtime,
                      progress=False)
    try:
        trainer.run_training()
    finally:
        trainer.close()
    first = [r["avg_reward_per_step"] for r in _rows(run_dir / "metrics.csv")[:2]]
    other = [r["avg_reward_per_step"] for r in _rows(tmp_path / "seed1" / "metrics.csv")]
    assert first != other


def test_a_weight_averaged_policy_is_saved_and_evaluated_beside_the_online_network(tiny_run, tiny_training, tmp_path):
    import reach_stack.train as train_module
    from reach_stack.train import Trainer

    out = tmp_path / "ema"
    trainer = Trainer(tiny_training.config(), out, agent_overrides={**tiny_training.agent, "ema_decay": 0.9},
                      runtime=tiny_training.runtime,
                      progress=False)
    real_save, best_saves, latest_saves = train_module.save_checkpoint, [], []

    def save_and_check(path, weights, metadata):
        if path == trainer.run.best_checkpoint:  # best.pt holds the average too, not the online net
            policy = trainer.agent.policy_net.state_dict()
            best_saves.append(all(torch.equal(weights[k], policy[k]) for k in policy))
        if path == trainer.run.latest_checkpoint:
            latest_saves.append(metadata.env_steps)
        return real_save(path, weights, metadata)

    train_module.save_checkpoint = save_and_check
    try:
        trainer.run_training()
        policy = {k: v.clone() for k, v in trainer.agent.policy_net.state_dict().items()}
        online = trainer.agent.online.state_dict()
    finally:
        train_module.save_checkpoint = real_save
        trainer.close()
    assert best_saves and all(best_saves)
    assert latest_saves == [100, 200, 300]  # the checkpoint at the last step is the final save: written once
    saved = load_checkpoint(out / "checkpoints" / "latest.pt").weights
    assert all(torch.equal(saved[k], policy[k]) for k in policy)
    assert not torch.equal(saved["trunk.0.weight"], online["trunk.0.weight"])
    with (out / "eval.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(row["online_success_rate"] != "" for row in rows)
    # the online network learns exactly as it does without the average (same seed): acting never uses it
    with (tiny_run[0] / "metrics.csv").open(newline="") as f, (out / "metrics.csv").open(newline="") as g:
        plain, averaged = list(csv.DictReader(f)), list(csv.DictReader(g))
    assert [r["loss"] for r in averaged] == [r["loss"] for r in plain]


@pytest.mark.parametrize(("goal_policy", "met"), [("greedy", False), ("guarded", True)])
def test_the_success_goal_is_judged_on_the_chosen_policys_evaluation(tiny_training, tmp_path, goal_policy, met):
    from reach_stack.train import Trainer

    config = tiny_training.config(stop_at_success=0.9, goal_policy=goal_policy)
    trainer = Trainer(config, tmp_path / "run", agent_overrides=tiny_training.agent,
                      runtime=tiny_training.runtime, progress=False)
    try:
        assert trainer._meets_goal({"success_rate": 0.5, "guarded_success_rate": 0.95}) is met
        assert trainer._meets_goal({"success_rate": 0.95, "guarded_success_rate": 0.5}) is not met
    finally:
        trainer.close()


def test_an_unknown_goal_policy_is_refused_naming_the_valid_ones(tiny_training):
    from reach_stack.errors import ReachError

    with pytest.raises(ReachError, match="greedy, guarded"):
        tiny_training.config(goal_policy="lucky")


def test_a_csv_of_an_older_run_gets_todays_header_so_new_rows_line_up(tmp_path):
    from reach_stack.runs import CsvLog

    path = tmp_path / "eval.csv"
    path.write_text("step,success_rate\n100,0.5\n")
    log = CsvLog(path, ["step", "success_rate", "guarded_success_rate"])
    log.append({"step": 200, "success_rate": 0.6, "guarded_success_rate": 0.9})
    assert log.rows() == [{"step": "100", "success_rate": "0.5", "guarded_success_rate": ""},
                          {"step": "200", "success_rate": "0.6", "guarded_success_rate": "0.9"}]


def test_a_csv_with_columns_this_version_does_not_write_is_refused_not_truncated(tmp_path):
    from reach_stack.errors import ReachError
    from reach_stack.runs import CsvLog

    path = tmp_path / "eval.csv"
    path.write_text("step,success_rate,from_the_future\n100,0.5,7\n")
    with pytest.raises(ReachError, match="from_the_future"):
        CsvLog(path, ["step", "success_rate"])
    assert path.read_text() == "step,success_rate,from_the_future\n100,0.5,7\n"
