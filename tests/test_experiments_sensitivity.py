"""Sensitivity study: the exact kinematic columns, and the quick sweep end to end through the CLI and report."""

import json
import time
from pathlib import Path

import numpy as np
import pytest

from reach_stack.actions import make_action_set
from reach_stack.cli import main
from reach_stack.experiments.sensitivity import (
    PAPER_TABLE2_CM,
    kinematics_job,
    nominal_fixed_target,
    steps_to_reach,
    target_of,
)
from reach_stack.targets import TargetConfig
from robots.catalogue import get_robot
from robots.description import scaled

LEVELS = (1.0, 1.05, 1.10, 1.15, 1.20)


@pytest.fixture(scope="module", params=["puma560", "rv6sl"])
def kinematic_rows(request, tmp_path_factory):
    out = tmp_path_factory.mktemp("kin")
    return request.param, [kinematics_job({"robot": request.param, "level": s, "seeds": 2}, out, out) for s in LEVELS]


def test_ik_fk_error_grows_with_the_link_scale(kinematic_rows):
    _, rows = kinematic_rows
    errors = [r["ik_fk_cm"] for r in rows]
    assert errors[0] < 0.05  # the nominal model is right about the nominal arm
    assert all(b > a + 1.0 for a, b in zip(errors, errors[1:], strict=False))


def test_calibrated_ik_fk_stays_within_two_millimetres(kinematic_rows):
    _, rows = kinematic_rows
    for level, row in zip(LEVELS, rows, strict=True):
        assert max(row["calibrated_ik_fk_cm"]) <= 0.2
        assert np.allclose(row["identified_scale"], level, atol=0.005)


def test_lattice_floors_are_zero_on_the_nominal_arm_and_the_fine_set_is_finer(kinematic_rows):
    _, rows = kinematic_rows
    assert rows[0]["floor_paper_cm"] < 1e-6 and rows[0]["floor_fine_cm"] < 1e-6
    for row in rows[1:]:
        assert row["floor_paper_cm"] > 0.1  # the target left the 5-degree lattice of the grown arm
        assert row["floor_fine_cm"] < 1.0  # 1-degree steps get within a centimetre
        assert row["floor_fine_cm"] < row["ik_fk_cm"]


def test_the_target_stays_where_the_nominal_arm_had_it():
    nominal = get_robot("puma560")
    grown = scaled(nominal, 1.2)
    target = nominal_fixed_target(grown, TargetConfig(), np.random.default_rng(0))
    assert np.allclose(target, target_of(nominal), atol=1e-12)


@pytest.mark.parametrize(("k", "expected"), [(0, 0), (3, 3), (4, 2), (5, 1), (6, 2), (9, 3), (-7, 3)])
def test_steps_to_reach_counts_large_steps_and_overshoot(k, expected):
    fine = make_action_set("fine")
    assert steps_to_reach(np.array([[k, 0, 0]]), fine)[0] == expected
    assert steps_to_reach(np.array([[k, k, 0]]), make_action_set("paper"))[0] == 2 * abs(k)


@pytest.fixture(scope="module")
def quick_sweep(tmp_path_factory):
    """The quick sweep of puma560 at x1.1, its DRL jobs at 150 env steps instead of --quick's 300 (two epochs and
    one evaluation each: the pipeline end to end), kept for the tests of this module (which rerun it)."""
    import reach_stack.experiments.sensitivity as sensitivity
    from reach_stack.experiments.budgets import quick_budget

    out = tmp_path_factory.mktemp("exp") / "sensitivity-quick"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sensitivity, "QUICK_BUDGET", quick_budget(150))
        t0 = time.perf_counter()
        code = main(["experiment", "sensitivity", "--quick", "--robot", "puma560", "--levels", "1.1", "--out",
                     str(out), "--json"])
        yield out, code, time.perf_counter() - t0


def test_quick_sensitivity_for_one_robot_and_level_runs_every_job(quick_sweep):
    # its wall-clock is a benchmark figure (reported in the issue notes), not a unit-test assertion
    out, code, _ = quick_sweep
    assert code == 0
    results = sorted(out.glob("jobs/**/result.json"))
    assert len(results) == 7  # kinematics + 2 rewards x 2 action sets + the 2 precise jobs
    drl = [json.loads(p.read_text()) for p in results if "drl-" in str(p)]
    assert {(d["params"]["reward"], d["params"]["action_set"]) for d in drl} == {
        ("distance", "paper"), ("distance", "fine"), ("paper", "paper"), ("paper", "fine"), ("log-distance", "fine"),
        ("log-distance", "paper")}
    for d in drl:
        assert d["code_version"]
        if "stop_at_success" in d["params"]:  # a precise job may stop at its first greedy success
            assert 0 < d["result"]["env_steps"] <= d["params"]["budget"]["steps"]
        else:
            assert d["result"]["env_steps"] == d["params"]["budget"]["steps"]
        assert (out / "jobs" / d["job"] / "train" / "checkpoints" / "latest.pt").is_file()
        assert d["result"]["rollout"]["final_distance_cm"] >= 0


def test_a_restarted_sweep_skips_the_finished_jobs(quick_sweep, capsys):
    out, _, _ = quick_sweep
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("jobs/**/result.json")}
    capsys.readouterr()
    assert main(["experiment", "sensitivity", "--quick", "--robot", "puma560", "--levels", "1.1", "--out",
                 str(out), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["jobs"] == {"done": 0, "skipped": 7, "failed": 0}
    assert {p: p.stat().st_mtime_ns for p in out.glob("jobs/**/result.json")} == stamps
    row = printed["summary"]["rows"][0]
    assert row["ik_fk_cm"] > 5 * row["calibrated_ik_fk_cm"]["mean"]


def test_report_puts_our_numbers_beside_the_papers_and_labels_quick_runs(quick_sweep, tmp_path):
    out, _, _ = quick_sweep
    assert main(["report", "--results", str(out.parent), "--out", str(tmp_path / "docs")]) == 0
    report = (tmp_path / "docs" / "report.md").read_text()
    assert "QUICK MODE" in report
    assert f"{PAPER_TABLE2_CM[1.10][1]:.2f}" in report and f"{PAPER_TABLE2_CM[1.10][0]:.2f}" in report
    figure = tmp_path / "docs" / "figures" / "sensitivity_puma560.png"
    assert figure.is_file() and figure.stat().st_size > 1000
    assert "Regenerate: `reach-stack experiment sensitivity --robot puma560" in report
    raw = json.loads((tmp_path / "docs" / "results" / "sensitivity.json").read_text())
    assert len(raw["jobs"]) == 7 and raw["manifest"]["options"]["quick"] is True
    assert "DRL log-distance/fine" in report and "DRL log-distance/paper" in report
    assert "within 1 mm of that action set's floor" in report


def test_report_refuses_results_of_mixed_code_versions(quick_sweep, tmp_path, capsys):
    import shutil

    out, _, _ = quick_sweep
    copy = tmp_path / "results" / "sensitivity-quick"
    shutil.copytree(out, copy)
    stale = next(copy.glob("jobs/**/drl-paper-fine/**/result.json"))
    payload = json.loads(stale.read_text())
    stale.write_text(json.dumps({**payload, "code_version": "0.0.1-old"}))
    assert main(["report", "--results", str(copy.parent), "--out", str(tmp_path / "docs")]) == 1
    err = capsys.readouterr().err
    assert "0.0.1-old" in err and "--rerun" in err



def _rows(counts: list[int]) -> dict:
    from reach_stack.experiments.tables import mean_std

    return {"rows": [{"robot": "puma560", "level": 1.0 + 0.05 * i, "ik_fk_cm": 1.0 + i,
                      "drl": {"distance/paper": mean_std([0.5 + 0.1 * k for k in range(n)])}}
                     for i, n in enumerate(counts)]}


def test_a_table_with_unequal_seed_counts_says_each_cells_n(tmp_path) -> None:
    from reach_stack.experiments.tables import sensitivity_section

    text = sensitivity_section(_rows([3, 1]), tmp_path, "cmd")
    assert "(n=3)" in text and "(n=1)" in text and "seeds per cell differ" in text


def test_a_table_with_equal_seed_counts_says_it_once(tmp_path) -> None:
    from reach_stack.experiments.tables import sensitivity_section

    text = sensitivity_section(_rows([3, 3]), tmp_path, "cmd")
    assert "3 seeds per cell" in text and "(n=" not in text


def test_the_goals_name_the_levels_that_miss_and_those_the_fine_floor_rules_out() -> None:
    from reach_stack.experiments.tables import mean_std, sensitivity_goals

    rows = [{"robot": "puma560", "level": 1.05, "ik_fk_cm": 4.4, "floor_paper_cm": 0.86, "floor_fine_cm": 0.45,
             "drl": {"distance/paper": mean_std([0.86]), "distance/fine": mean_std([0.40])}},
            {"robot": "puma560", "level": 1.10, "ik_fk_cm": 8.9, "floor_paper_cm": 1.64, "floor_fine_cm": 0.55,
             "drl": {"distance/paper": mean_std([2.50]), "distance/fine": mean_std([1.20])}}]
    lines = sensitivity_goals(rows).splitlines()
    paper = next(line for line in lines if "DRL distance/paper" in line)
    fine = next(line for line in lines if "DRL distance/fine" in line)
    assert "NOT met (x1.10: 2.50 cm)" in paper and "x1.05" not in paper  # 0.86 <= 0.86 + 0.5
    assert "NOT met (x1.10: 1.20 cm)" in fine and "floor is above 0.5 cm at x1.10 (0.55 cm)" in fine
    assert "x1.05" not in fine
    assert "optimum" not in paper  # no DP numbers given: nothing claimed about them


def test_a_level_without_its_floor_is_not_judged_against_a_floor_of_zero() -> None:
    from reach_stack.experiments.tables import mean_std, sensitivity_goals

    rows = [{"robot": "puma560", "level": 1.05, "drl": {"distance/paper": mean_std([0.86])}}]  # no kinematics
    (line,) = [line for line in sensitivity_goals(rows).splitlines() if "DRL distance/paper" in line]
    assert "NOT met" in line and "not judged at x1.05: no floor there yet" in line and "0.86 cm" not in line


def test_the_sign_reward_goal_says_where_its_own_optimum_misses_the_bound() -> None:
    from reach_stack.experiments.tables import mean_std, sensitivity_goals

    rows = [{"robot": "rv6sl", "level": level, "ik_fk_cm": level, "floor_paper_cm": 0.0, "floor_fine_cm": 0.0,
             "dp_final_paper_set_cm": {"distance": 0.0, "paper": dp},
             "drl": {"paper/paper": mean_std([drl])}} for level, dp, drl in ((1.0, 5.57, 7.9), (1.05, 0.0, 0.2))]
    (line,) = [line for line in sensitivity_goals(rows).splitlines() if "DRL paper/paper" in line]
    assert "NOT met (x1.00: 7.90 cm)" in line and "optimum (DP) ends beyond the bound at x1.00 (5.57 cm)" in line
    assert "x1.05" not in line


@pytest.mark.parametrize(("action_set", "floor_range_m"), [("fine", (0.003, 0.006)), ("paper", (0.006, 0.012))])
def test_a_precise_job_succeeds_only_within_a_millimetre_of_its_action_sets_floor_and_trains_that_way(
        action_set, floor_range_m) -> None:
    from reach_stack.experiments.grid import SweepOptions
    from reach_stack.experiments.sensitivity import PRECISE_BUDGET, drl_run, floor_m, stages

    (jobs,) = stages(SweepOptions(robots=("puma560",), seeds=1, levels=(1.05,), quick=False))
    (precise,) = [job for job in jobs if job.name.endswith(f"drl-log-distance-{action_set}/s0")]
    floor = floor_m("puma560", 1.05, action_set)
    assert floor_range_m[0] < floor < floor_range_m[1]  # neither lattice holds this target exactly
    assert precise.params["success_threshold_m"] == pytest.approx(floor + 0.001, abs=1e-6)
    config, _, _ = drl_run(precise.params)
    assert (config.reward, config.action_set, config.stop_at_success) == ("log-distance", action_set, 1.0)
    assert config.success_threshold_m == precise.params["success_threshold_m"] and config.steps == PRECISE_BUDGET.steps
    others = [drl_run(job.params)[0] for job in jobs if "drl-" in job.name and "log-distance" not in job.name]
    assert len(others) == 4 and all(c.success_threshold_m == 0.02 and c.stop_at_success is None for c in others)


def test_the_floor_columns_and_the_precise_thresholds_come_from_the_same_search() -> None:
    from reach_stack.experiments.sensitivity import floor_m, kinematics_job

    numbers = kinematics_job({"robot": "rv6sl", "level": 1.1, "seeds": 1}, Path("unused"), Path("unused"))
    assert 100 * floor_m("rv6sl", 1.1, "paper") == pytest.approx(numbers["floor_paper_cm"], abs=1e-9)
    assert 100 * floor_m("rv6sl", 1.1, "fine") == pytest.approx(numbers["floor_fine_cm"], abs=1e-9)


def test_a_precise_job_that_stops_at_its_first_greedy_success_counts_as_finished(tmp_path) -> None:
    from functools import partial

    from reach_stack.experiments.budgets import QUICK_AGENT, TrainBudget
    from reach_stack.experiments.grid import Job, open_results, read_results
    from reach_stack.experiments.runner import run_jobs
    from reach_stack.experiments.sensitivity import drl_job, drl_run
    from reach_stack.experiments.training import run_is_current

    budget = TrainBudget(steps=300, epoch_steps=75, eval_every_steps=75, checkpoint_every_steps=75,
                         agent=QUICK_AGENT)
    params = {"robot": "puma560", "level": 1.05, "seed": 0, "reward": "log-distance", "action_set": "fine",
              "success_threshold_m": 2.0, "stop_at_success": 1.0, "budget": budget.to_dict()}  # 2 m: any pose
    job = Job("puma560/x1.05/drl-log-distance-fine/s0", drl_job, params, check=partial(run_is_current, drl_run))
    root = open_results(tmp_path / "r", "sensitivity", {"quick": True})
    (first,) = run_jobs([job], root)
    assert first.status == "done"
    (payload,) = read_results(root)
    assert payload["result"]["env_steps"] == 75 and payload["result"]["rollout"]["success"]  # stopped early
    (again,) = run_jobs([job], root)
    assert again.status == "skipped"  # not resumed towards the 300-step budget


def test_the_sweep_runs_every_kinematics_job_first_and_the_drl_jobs_seed_by_seed() -> None:
    from reach_stack.experiments.grid import SweepOptions
    from reach_stack.experiments.sensitivity import stages

    (jobs,) = stages(SweepOptions(robots=("puma560",), seeds=3, quick=True))
    kinematics, drl = jobs[:5], jobs[5:]
    assert [job.name.split("/")[-1] for job in kinematics] == ["kinematics"] * 5
    seeds = [job.params["seed"] for job in drl]
    assert seeds == sorted(seeds) and len(drl) == 3 * 5 * 6  # seeds x levels x (4 variants + 2 precise)
