"""The transfer experiment: shipped policies on scaled mock CAN arms, random targets, declared stops, IK/FK on
the same targets; statistics per seed."""

import json

import numpy as np
import pytest

from reach_stack.cli import main
from reach_stack.experiments import transfer
from reach_stack.experiments.sensitivity import ik_fk_error_m
from reach_stack.seeds import Purpose, stream_of
from robots.catalogue import get_robot
from robots.description import scaled


@pytest.fixture
def recorded(monkeypatch):
    """deploy_on_mock replaced by a recorder: per call its arguments; each episode ends 1 cm away, but those of
    the nominal policy at x1.10, which end 5 cm away."""
    calls = []

    def fake_deploy(path, robot, level, episodes, seed, targets, oracle_stop, seeds, camera, revisit_guard):
        calls.append({"path": path, "level": level, "episodes": episodes, "targets": targets,
                      "oracle_stop": oracle_stop, "seeds": seeds, "camera": camera, "guard": revisit_guard})
        far = "nominal" in str(path) and level == 1.10
        return {"final_distance_cm": [5.0 if far else 1.0] * episodes, "success": [not far] * episodes,
                "ended_by": ["stop"] * episodes, "faults": []}

    monkeypatch.setattr(transfer, "deploy_on_mock", fake_deploy)
    return calls


def test_a_sweep_deploys_each_policy_on_its_seeds_targets_with_the_policys_own_stop(recorded, tmp_path, capsys):
    assert main(["experiment", "transfer", "--quick", "--robot", "puma560", "--seeds", "2", "--levels", "1.0", "1.1",
                 "--out", str(tmp_path / "t"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["jobs"] == {"done": 8, "skipped": 0, "failed": 0}  # 2 policies x 2 levels x 2 seeds
    assert {c["path"].name for c in recorded} == {"puma560.pt"}
    assert {c["path"].parent.name for c in recorded} == {"pretrained", "nominal"}
    assert not any(c["oracle_stop"] for c in recorded)  # only the policy's stop or the step limit end episodes
    assert all(c["guard"] for c in recorded)  # as deploy runs a policy by default
    for call in recorded:
        assert all(stream_of(s)[0] is Purpose.TRANSFER for s in call["seeds"])
        assert np.allclose(call["targets"], transfer.episode_targets("puma560", call["seeds"]))
    seeds_by_stream = {tuple(c["seeds"]) for c in recorded}
    assert len(seeds_by_stream) == 2  # one stream per seed, the same for every policy and level
    cameras = {c["seeds"][0]: c["camera"] for c in recorded}
    assert len(set(cameras.values())) == 2  # one camera offset per seed, the same for every policy and level
    for shift, turn in cameras.values():
        assert 0 < max(map(abs, shift)) <= transfer.CAMERA_SHIFT_M and 0 < max(map(abs, turn)) <= 2.0
    rows = {r["level"]: r["controllers"] for r in out["summary"]["rows"]}
    assert rows[1.1]["policy:nominal"]["success"] == {"mean": 0.0, "std": 0.0, "n": 2}
    assert rows[1.1]["policy:robust"]["median_cm"]["mean"] == 1.0
    assert rows[1.0]["ik_nominal"]["median_cm"]["mean"] < 0.1  # exact model: IK/FK lands on the target


def test_the_baselines_are_ik_fk_on_the_jobs_own_targets():
    targets = transfer.episode_targets("puma560", transfer.episode_seeds(0, 3))
    got = transfer.baselines_cm("puma560", 1.2, targets)
    nominal = get_robot("puma560")
    assert got["ik_nominal"] == pytest.approx([100 * ik_fk_error_m(nominal, scaled(nominal, 1.2), t) for t in targets])
    assert min(got["ik_nominal"]) > 2.0  # 20 % longer links: the nominal model misses by centimetres
    assert max(got["ik_calibrated"]) < 0.5  # the calibrated model finds the scale


def test_target_streams_differ_per_seed_and_never_meet_a_training_stream():
    a, b = transfer.episode_seeds(0, 5), transfer.episode_seeds(1, 5)
    assert not set(a) & set(b)
    assert all(stream_of(s)[0] is Purpose.TRANSFER for s in a + b)


def test_the_report_section_has_a_table_per_robot_and_two_figures(recorded, tmp_path, capsys):
    assert main(["experiment", "transfer", "--quick", "--robot", "puma560", "--out", str(tmp_path / "t"),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    text = transfer.render(summary, tmp_path / "figures", "reach-stack experiment transfer")
    assert "| link scale | robust policy (shipped): reached / median cm" in text
    assert (tmp_path / "figures" / "transfer_success_puma560.png").stat().st_size > 1000
    assert (tmp_path / "figures" / "transfer_error_puma560.png").stat().st_size > 1000


def test_an_unknown_policy_name_is_refused_naming_the_known_ones():
    with pytest.raises(KeyError, match="known: robust, nominal"):
        transfer.policy_file("best", "puma560")


def test_a_target_the_camera_did_not_see_counts_as_missed_and_stays_out_of_the_medians():
    def payload(seed, camera):
        return {"params": {"robot": "puma560", "level": 1.1, "seed": seed, "policy": "robust"},
                "result": {"policy": {"final_distance_cm": [1.0, 1.0], "faults": []}, "ik_nominal": [8.0, 9.0],
                           "ik_calibrated": [0.1, 0.1], "ik_camera": camera, "localisation_cm": [0.5, None]}}

    row = transfer.summarise([payload(0, [1.5, None]), payload(1, [3.0, None])])["rows"][0]
    assert row["controllers"]["ik_camera"]["success"]["mean"] == 0.25  # 1 of 2, then 0 of 2
    assert row["controllers"]["ik_camera"]["median_cm"]["mean"] == 2.25  # 1.5 and 3.0, the unseen left out
    assert row["localisation"] == {"targets": 4, "seen_rate": 0.5, "median_cm": 0.5, "p90_cm": 0.5}


def test_the_camera_localised_baseline_sees_the_moved_cameras_error():
    targets = transfer.episode_targets("puma560", transfer.episode_seeds(0, 4))
    still = transfer.baselines_cm("puma560", 1.0, targets)
    moved = transfer.baselines_cm("puma560", 1.0, targets, {"shift_m": [0.02, 0.0, 0.0], "turn_deg": [0.0, 2.0]})
    assert np.median(still["localisation_cm"]) < 1.0  # the calibrated camera where it was calibrated
    assert np.median(moved["localisation_cm"]) > np.median(still["localisation_cm"]) + 1.0
    assert moved["ik_camera"] == pytest.approx(moved["localisation_cm"], abs=0.05)  # exact model: IK hits the estimate


def test_a_robot_without_shipped_policies_is_refused_naming_the_files_it_looked_for(monkeypatch, tmp_path):
    from reach_stack.experiments.errors import ExperimentError
    from reach_stack.experiments.grid import SweepOptions

    monkeypatch.setattr(transfer, "NOMINAL_DIR", tmp_path)
    monkeypatch.setattr(transfer, "PRETRAINED_DIR", tmp_path)
    with pytest.raises(ExperimentError, match=r"no policy to transfer for robot 'puma560'.*puma560.pt"):
        transfer.stages(SweepOptions(robots=("puma560",)))
