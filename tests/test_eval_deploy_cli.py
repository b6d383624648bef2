"""`reach-stack eval` and `reach-stack deploy` from the command line: outputs, refused policies, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

import reach_stack.deploy as deploy_module
from reach_stack.cli import main
from reach_stack.policy_files import PRETRAINED_DIR
from robots.catalogue import list_robots


def _eval(policy, out, *extra, episodes: int = 2):
    """`reach-stack eval` of `policy` on the fixed target. Its greedy episodes all start at home, so each repeats
    the first: `episodes=1` where a test reads no count or rate of them."""
    return main(["eval", "--policy", str(policy), "--robot", "puma560", "--targets", "fixed", "--episodes",
                 str(episodes), "--json", "--out", str(out), *extra])


def _video_frames(path) -> int:
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened(), f"cv2 cannot open {path}"
    frames = 0
    while capture.read()[0]:
        frames += 1
    capture.release()
    return frames


def test_eval_prints_json_figures_and_writes_a_video_and_filmstrip(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    assert _eval(run_dir, tmp_path) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and 0.0 <= summary["success_rate"] <= 1.0
    d_mean, d_median, d_p90 = (summary[f"final_distance_cm_{k}"] for k in ("mean", "median", "p90"))
    assert 0.0 <= d_median <= d_p90 and d_mean >= 0.0
    # both recorded episodes: one frame before the first step and one after each step
    assert _video_frames(tmp_path / "eval.mp4") == 2 * (summary["mean_episode_length"] + 1)
    strip = cv2.imread(str(tmp_path / "filmstrip.png"))
    assert strip is not None and strip.shape[1] > 4 * strip.shape[0]  # frames side by side


def test_eval_of_a_checkpoint_file_matches_eval_of_its_run_folder(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    assert _eval(run_dir, tmp_path / "a", "--record", "0", episodes=1) == 0
    from_dir = json.loads(capsys.readouterr().out)
    assert _eval(run_dir / "checkpoints" / "best.pt", tmp_path / "b", "--record", "0", episodes=1) == 0
    from_file = json.loads(capsys.readouterr().out)
    assert {k: v for k, v in from_dir.items() if k != "policy"} == {k: v for k, v in from_file.items()
                                                                      if k != "policy"}
    assert not (tmp_path / "a" / "eval.mp4").exists()


def test_eval_epsilon_is_reported_and_an_out_of_range_value_is_refused(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    assert _eval(run_dir, tmp_path, "--record", "0", "--epsilon", "0.5") == 0
    assert json.loads(capsys.readouterr().out)["epsilon"] == 0.5
    with pytest.raises(SystemExit):
        _eval(run_dir, tmp_path, "--epsilon", "1.5")
    assert "must be in [0, 1]" in capsys.readouterr().err


def test_epsilon_policy_takes_random_actions_at_the_given_rate_and_none_at_zero():
    from policies.errors import ConfigError
    from policies.policy import EpsilonPolicy, FunctionPolicy

    always_zero = FunctionPolicy(lambda obs: 0)
    assert {EpsilonPolicy(always_zero, 6, 0.0).act(None) for _ in range(1000)} == {0}
    explorer = EpsilonPolicy(always_zero, 6, 0.3, seed=1)
    actions = np.array([explorer.act(None) for _ in range(6000)])
    # a random action is 0 one time in 6: non-zero actions come at 0.3 * 5/6 = 0.25
    assert abs(np.mean(actions != 0) - 0.25) < 0.02 and set(actions) == set(range(6))
    with pytest.raises(ConfigError, match="epsilon"):
        EpsilonPolicy(always_zero, 6, -0.1)


def test_a_policy_acts_in_episodes_that_end_at_the_threshold_it_was_trained_to(tiny_run):
    import dataclasses

    from policies.checkpoint import load_checkpoint
    from reach_stack.env import ReachConfig
    from reach_stack.policy_files import policy_env_config

    out, _, _ = tiny_run
    meta = load_checkpoint(out / "checkpoints" / "latest.pt").metadata
    precise = dataclasses.replace(meta, extra={**meta.extra, "success_threshold_m": 0.0055})
    assert policy_env_config(precise, "fixed").success_threshold_m == 0.0055
    older = dataclasses.replace(meta, extra={})  # a file that does not say: the env's default
    assert policy_env_config(older, "fixed").success_threshold_m == ReachConfig().success_threshold_m


def test_eval_refuses_a_policy_for_another_robot_naming_what_differs(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    assert main(["eval", "--policy", str(run_dir), "--robot", "rv6sl", "--episodes", "1", "--out",
                 str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "robot: checkpoint has 'puma560', expected 'rv6sl'" in err


def test_eval_refuses_a_truncated_checkpoint(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    broken = tmp_path / "truncated.pt"
    data = (run_dir / "checkpoints" / "latest.pt").read_bytes()
    broken.write_bytes(data[: len(data) // 2])
    assert _eval(broken, tmp_path / "out") == 1
    assert "truncated" in capsys.readouterr().err


def test_eval_refuses_a_checkpoint_whose_weights_were_altered(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    payload = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)
    name = next(iter(payload["weights"]))
    payload["weights"][name] = payload["weights"][name] + 1e-3  # the stored checksum no longer matches
    torch.save(payload, tmp_path / "altered.pt")
    assert _eval(tmp_path / "altered.pt", tmp_path / "out") == 1
    assert "altered" in capsys.readouterr().err


def test_pretrained_for_a_robot_without_a_shipped_policy_is_a_clear_error(tmp_path, capsys):
    missing = [r for r in list_robots() if not (PRETRAINED_DIR / f"{r}.pt").is_file()]
    if not missing:
        pytest.skip("every catalogue robot ships a pretrained policy")
    assert main(["eval", "--policy", "pretrained", "--robot", missing[0], "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert f"no pretrained policy for '{missing[0]}'" in err and "--policy PATH" in err


# -- deploy: bad input is refused before anything moves --------------------------------------------

@pytest.fixture
def no_backend(monkeypatch):
    """Fails the test if a backend is opened (connecting an arm would move it home)."""
    opened = []

    def spy(*args, **kwargs):
        opened.append(args)
        raise AssertionError("a backend was opened for input that should have been refused")

    monkeypatch.setattr(deploy_module, "open_backend", spy)
    return opened


def _deploy(policy, out, *extra):
    return main(["deploy", "--policy", str(policy), "--episodes", "1", "--json", "--out", str(out), *extra])


def test_deploy_refuses_a_policy_for_another_robot(tiny_run, tmp_path, capsys, no_backend):
    run_dir, _, _ = tiny_run
    assert _deploy(run_dir, tmp_path, "--robot", "rv6sl") == 1
    assert "expected 'rv6sl'" in capsys.readouterr().err


def test_deploy_unknown_backend_lists_the_valid_ones(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    assert _deploy(run_dir, tmp_path, "--backend", "serial") == 1
    err = capsys.readouterr().err
    assert "unknown backend 'serial'" in err and "can, sim" in err


@pytest.mark.parametrize(("target", "message"), [
    (["somewhere"], "unknown target mode 'somewhere'"),
    (["0.3", "0.1"], "--target takes X Y Z"),
    (["0.3", "0.1", "nan"], "must be finite"),
])
def test_deploy_bad_target_is_refused(tiny_run, tmp_path, capsys, no_backend, target, message):
    run_dir, _, _ = tiny_run
    assert _deploy(run_dir, tmp_path, "--target", *target) == 1
    assert message in capsys.readouterr().err


def test_deploy_missing_policy_file_is_refused(tmp_path, capsys, no_backend):
    assert _deploy(tmp_path / "nothing.pt", tmp_path) == 1
    assert "no checkpoint file" in capsys.readouterr().err



def test_eval_reports_the_success_threshold_the_policy_was_trained_to(tiny_run, tmp_path, capsys):
    import dataclasses

    from policies.checkpoint import load_checkpoint, save_checkpoint

    run_dir, _, _ = tiny_run
    ckpt = load_checkpoint(run_dir / "checkpoints" / "best.pt")
    precise = save_checkpoint(tmp_path / "precise.pt", ckpt.weights, dataclasses.replace(
        ckpt.metadata, extra={**ckpt.metadata.extra, "success_threshold_m": 0.0055}))
    assert _eval(precise, tmp_path, "--record", "0", episodes=1) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["success_threshold_cm"] == 0.55 and summary["distance_source"].startswith("simulator ground truth")
    assert main(["eval", "--policy", str(precise), "--targets", "fixed", "--episodes", "1", "--record", "0",
                 "--out", str(tmp_path)]) == 0
    assert "(distance at the end < 0.55 cm, the simulator's true distance)" in capsys.readouterr().out


def test_deploy_refuses_the_revisit_guard_with_the_ik_fallback_before_connecting(tiny_run, tmp_path, capsys,
                                                                                no_backend):
    run_dir, _, _ = tiny_run
    assert main(["deploy", "--policy", str(run_dir), "--fallback", "ik", "--revisit-guard", "--out",
                 str(tmp_path)]) == 1
    assert "--revisit-guard does not apply with --fallback ik" in capsys.readouterr().err


def test_deploy_refuses_a_target_out_of_the_policys_reach_before_connecting(tiny_run, tmp_path, capsys, no_backend):
    run_dir, _, _ = tiny_run
    assert _deploy(run_dir, tmp_path, "--target", "3.0", "0.0", "1.0") == 1
    err = capsys.readouterr().err
    assert "out of the policy's reach" in err and "no closer than" in err and "cm" in err


def _policy_metadata(run_dir, **extra):
    import dataclasses

    from policies.checkpoint import load_checkpoint

    metadata = load_checkpoint(run_dir / "checkpoints" / "best.pt").metadata
    return dataclasses.replace(metadata, extra={**metadata.extra, **extra})


def test_a_target_outside_the_trained_region_gets_a_note_and_one_inside_none(tiny_run):
    import numpy as np

    from hal.open_arm import ArmSpec
    from reach_stack.deploy import check_deploy_target
    from robots.catalogue import get_robot
    from robots.workspace import ee_positions

    model = get_robot("puma560")
    metadata = _policy_metadata(tiny_run[0], targets="random")
    pose = model.home.copy()
    pose[:3] += np.radians([10.0, -10.0, 10.0])
    inside = ee_positions(model, pose[None])[0]
    assert check_deploy_target(model, ArmSpec(), metadata, inside) is None
    pose[0] = model.home[0] + np.radians(90.0)  # J1 far beyond the +-40 deg trained span
    note = check_deploy_target(model, ArmSpec(), metadata, ee_positions(model, pose[None])[0])
    assert note is not None and "outside the region the policy was trained on" in note


def test_a_fixed_target_policy_gets_a_note_for_any_other_target(tiny_run):
    import numpy as np

    from hal.open_arm import ArmSpec
    from reach_stack.deploy import check_deploy_target
    from reach_stack.targets import TargetConfig, fixed_target
    from robots.catalogue import get_robot

    model = get_robot("puma560")
    metadata = _policy_metadata(tiny_run[0])
    assert metadata.extra["targets"] == "fixed"
    trained = fixed_target(model, TargetConfig(), np.random.default_rng(0))
    assert check_deploy_target(model, ArmSpec(), metadata, trained) is None
    note = check_deploy_target(model, ArmSpec(), metadata, trained + np.array([0.0, 0.1, 0.0]))
    assert note is not None and "one fixed target" in note


def test_a_link_scale_other_than_the_policys_gets_a_note(tiny_run):
    from reach_stack.deploy import link_scale_note

    metadata = _policy_metadata(tiny_run[0])
    assert link_scale_note(metadata, metadata.link_scale) is None
    assert "trained on links x1.00, the arm has x1.10" in link_scale_note(metadata, 1.1)


def test_a_link_scale_inside_the_policys_randomisation_is_said_to_be_trained_on(tiny_run):
    import dataclasses

    from reach_stack.deploy import link_scale_note
    from reach_stack.randomisation import get_randomisation, randomisation_record

    metadata = _policy_metadata(tiny_run[0])
    robust = dataclasses.replace(metadata, extra={**metadata.extra, "randomisation": randomisation_record(
        "robust-v1", get_randomisation("robust-v1"))})
    assert "trained on links drawn from x0.90-x1.25" in link_scale_note(robust, 1.1)
    assert "expect centimetres of error" in link_scale_note(robust, 1.3)


def test_deploy_refuses_a_link_scale_for_a_real_can_arm_before_connecting(tiny_run, tmp_path, capsys, no_backend):
    run_dir, _, _ = tiny_run
    assert _deploy(run_dir, tmp_path, "--backend", "can", "--link-scale", "1.1") == 1
    assert "--link-scale sets the links of a simulated arm" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--camera-turn", "30", "0"], r"camera_turn_deg must be 2 finite numbers within \+-15"),
    (["--backend", "can", "--camera-shift", "0.01", "0", "0"], "a real arm's camera is where it is"),
])
def test_deploy_refuses_a_bad_or_real_arm_camera_offset_before_connecting(tiny_run, tmp_path, capsys, no_backend,
                                                                          flags, message):
    import re

    assert _deploy(tiny_run[0], tmp_path, *flags) == 1
    assert re.search(message, capsys.readouterr().err)


def test_deploy_hands_the_camera_offset_to_the_plant_it_opens(tiny_run, tmp_path, monkeypatch):
    import reach_stack.deploy as deploy_module

    class Opened(Exception):
        pass

    def spy(model, spec, *args, **kwargs):
        raise Opened(spec)

    monkeypatch.setattr(deploy_module, "open_backend", spy)
    with pytest.raises(Opened) as opened:
        _deploy(tiny_run[0], tmp_path, "--camera-shift", "0.02", "0", "-0.01", "--camera-turn", "2", "-1")
    spec = opened.value.args[0]
    assert (spec.camera_shift_m, spec.camera_turn_deg) == ((0.02, 0.0, -0.01), (2.0, -1.0))


@pytest.fixture
def legacy_policy(tmp_path):
    """A policy file as they were before the stop action: the `fine` set, no stop, no seed stream (its episodes
    were `seed + episode`)."""
    from policies.checkpoint import CheckpointMetadata, save_checkpoint
    from policies.networks import get_network
    from policies.observation import ObservationSpec

    spec = ObservationSpec(joints=3)
    return save_checkpoint(tmp_path / "legacy.pt", get_network("drl1", 12, spec).state_dict(), CheckpointMetadata(
        robot="puma560", action_set="fine", n_actions=12, network="drl1", observation=spec, env_steps=5000,
        extra={"seed": 0, "success_threshold_m": 0.02, "targets": "random"}))


def test_eval_refuses_a_policy_without_a_stop_and_says_how_to_evaluate_it(legacy_policy, tmp_path, capsys):
    assert main(["eval", "--policy", str(legacy_policy), "--episodes", "1", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "has no stop action" in err and "--oracle-stop" in err


def test_eval_reports_stops_first_passage_and_the_seed_stream_it_drew_from(tiny_run, tmp_path, capsys):
    run_dir, _, _ = tiny_run
    assert _eval(run_dir, tmp_path, "--record", "0") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["seed_stream"]["name"] == "cli:0" and summary["oracle_stop"] is False
    assert sum(summary["stops"].values()) == 2 and summary["stops"]["oracle"] == 0
    assert {"first_passage_rate", "steps_to_stop_mean", "seconds_to_stop_mean"} <= set(summary)
    assert "no episode ends on it" in summary["distance_source"]


def test_eval_warns_when_explicit_seeds_may_be_the_policys_training_episodes(legacy_policy, tmp_path, capsys):
    assert main(["eval", "--policy", str(legacy_policy), "--oracle-stop", "--episodes", "1", "--seed", "3",
                 "--record", "0", "--out", str(tmp_path / "out"), "--json"]) == 0
    err = capsys.readouterr().err
    assert "may be training episodes of this policy" in err and "seed + episode" in err
