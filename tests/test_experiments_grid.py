"""Sweep bookkeeping: run folders, skipping finished jobs, failures, and the code-version guard."""

import json
import sys
import types

import pytest

from policies.checkpoint import code_version
from reach_stack.cli import main
from reach_stack.errors import UnknownNameError
from reach_stack.experiments import get_experiment, list_experiments
from reach_stack.experiments.errors import (
    ExperimentError,
    JobInterruptedError,
    RayUnavailableError,
    VersionMismatchError,
)
from reach_stack.experiments.grid import MANIFEST, Job, is_finished, job_dir, open_results, read_results
from reach_stack.experiments.runner import RAY_HINT, RunnerConfig, run_jobs
from reach_stack.experiments.sensitivity import kinematics_job

CALLS: list[str] = []


def echo_task(params, run_dir, jobs_root):
    CALLS.append(params["name"])
    if params.get("fail"):
        raise RuntimeError("this job breaks on purpose")
    if params.get("interrupt"):
        raise JobInterruptedError("training stopped at step 10 of 20")
    return {"twice": 2 * params["x"]}


def _jobs(*xs, fail=()):
    return [Job(f"cell/x{x}", echo_task, {"name": f"x{x}", "x": x, "fail": x in fail}) for x in xs]


def test_each_job_writes_its_own_result_with_the_code_version(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    outcomes = run_jobs(_jobs(1, 2), root)
    assert [o.status for o in outcomes] == ["done", "done"]
    results = read_results(root)
    assert [r["result"]["twice"] for r in results] == [2, 4]
    assert all(r["code_version"] == code_version() for r in results)


def busy_task(params, run_dir, jobs_root):
    import time

    t0 = time.process_time()
    while time.process_time() - t0 < params["cpu_s"]:
        pass
    time.sleep(params["sleep_s"])
    return {}


def test_a_result_keeps_the_jobs_cpu_time_apart_from_its_wall_clock_and_the_report_sums_it(tmp_path):
    from reach_stack.experiments.report import compute_note

    root = open_results(tmp_path / "r", "unit", {"quick": True})
    run_jobs([Job("cell/busy", busy_task, {"cpu_s": 0.3, "sleep_s": 0.4})], root)
    (payload,) = read_results(root)
    assert 0.3 <= payload["cpu_s"] < payload["wall_s"] - 0.3  # the sleep is wall-clock, not CPU
    older = {"wall_s": 120.0}  # a result from before CPU time was kept
    note = compute_note([payload, older])
    assert f"{payload['cpu_s'] / 60:.1f} CPU-minutes" in note and "2.0 wall-clock minutes for 1 jobs" in note
    assert "wall-clock" not in compute_note([payload])


def test_a_narrower_sweep_keeps_the_folders_widest_options_in_its_manifest(tmp_path):
    from reach_stack.experiments.grid import read_manifest

    wide = {"robots": ["puma560"], "seeds": 3, "quick": True, "levels": [1.05, 1.1]}
    open_results(tmp_path / "r", "unit", wide)
    root = open_results(tmp_path / "r", "unit", {"robots": ["rv6sl"], "seeds": 1, "quick": True, "levels": [1.2]})
    assert read_manifest(root)["options"] == {"robots": ["puma560", "rv6sl"], "seeds": 3, "quick": True,
                                              "levels": [1.05, 1.1, 1.2]}
    open_results(root, "unit", {"robots": ["rv6sl"], "seeds": 1, "quick": True, "levels": None})
    assert read_manifest(root)["options"]["levels"] is None  # the experiment's own levels cover all
    open_results(root, "unit", {"robots": ["rv6sl"], "seeds": 1, "quick": True, "levels": [1.2]}, rerun=True)
    assert read_manifest(root)["options"]["seeds"] == 1  # --rerun starts over


def test_a_failing_job_is_reported_and_the_others_still_run(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    outcomes = {o.name: o for o in run_jobs(_jobs(1, 2, 3, fail=(2,)), root)}
    assert outcomes["cell/x2"].status == "failed" and "on purpose" in outcomes["cell/x2"].error
    assert outcomes["cell/x1"].status == outcomes["cell/x3"].status == "done"
    assert "RuntimeError" in (job_dir(root, _jobs(2)[0]) / "error.txt").read_text()
    CALLS.clear()
    again = {o.name: o.status for o in run_jobs(_jobs(1, 2, 3), root)}  # fixed: only the failed one reruns
    assert CALLS == ["x2"] and again == {"cell/x1": "skipped", "cell/x3": "skipped", "cell/x2": "done"}


def test_an_interrupted_job_without_a_result_is_run_again(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    job = _jobs(5)[0]
    job_dir(root, job).mkdir(parents=True)  # the folder of a job killed before it finished
    assert not is_finished(root, job)
    assert run_jobs([job], root)[0].status == "done" and is_finished(root, job)


def test_ctrl_c_inside_a_job_stops_the_sweep_and_leaves_no_result(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    interrupted = Job("cell/x7", echo_task, {"name": "x7", "x": 7, "interrupt": True})
    CALLS.clear()
    with pytest.raises(KeyboardInterrupt, match="step 10 of 20"):
        run_jobs([interrupted, *_jobs(8)], root)
    assert CALLS == ["x7"] and not is_finished(root, interrupted)  # x8 never started


def test_a_job_whose_parameters_changed_runs_again_from_an_empty_folder(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    old = Job("cell/x4", echo_task, {"name": "x4", "x": 4})
    assert run_jobs([old], root)[0].status == "done"
    (job_dir(root, old) / "leftover.ckpt").write_text("a checkpoint of the old definition")
    assert run_jobs([old], root)[0].status == "skipped"  # unchanged: finished
    changed = Job("cell/x4", echo_task, {"name": "x4", "x": 5})
    assert not is_finished(root, changed)
    outcome = run_jobs([changed], root)[0]
    assert outcome.status == "done" and outcome.payload["result"] == {"twice": 10}
    assert not (job_dir(root, changed) / "leftover.ckpt").exists()


SETTINGS = {"current": "v1"}


def check_settings(params, run_dir, jobs_root):
    """A job check: the folder's recorded settings are the ones in force now."""
    recorded = run_dir / "settings.txt"
    return recorded.is_file() and recorded.read_text() == SETTINGS["current"]


def settings_task(params, run_dir, jobs_root):
    CALLS.append(params["name"])
    (run_dir / "settings.txt").write_text(SETTINGS["current"])
    return {"settings": SETTINGS["current"]}


def test_a_finished_job_made_with_other_settings_runs_again_from_an_empty_folder(tmp_path, monkeypatch):
    monkeypatch.setitem(SETTINGS, "current", "v1")
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    job = Job("cell/s", settings_task, {"name": "s"}, check=check_settings)
    assert run_jobs([job], root)[0].status == "done"
    (job_dir(root, job) / "leftover.ckpt").write_text("a checkpoint made with v1")
    assert run_jobs([job], root)[0].status == "skipped" and is_finished(root, job)
    monkeypatch.setitem(SETTINGS, "current", "v2")  # same parameters, other settings (a changed preset)
    assert not is_finished(root, job)
    outcome = run_jobs([job], root)[0]
    assert outcome.status == "done" and outcome.payload["result"] == {"settings": "v2"}
    assert not (job_dir(root, job) / "leftover.ckpt").exists()


def test_a_finished_job_whose_run_folder_was_deleted_runs_again(tmp_path, monkeypatch):
    monkeypatch.setitem(SETTINGS, "current", "v1")
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    job = Job("cell/s", settings_task, {"name": "s"}, check=check_settings)
    run_jobs([job], root)
    (job_dir(root, job) / "settings.txt").unlink()  # the result cannot be checked against its run any more
    CALLS.clear()
    assert run_jobs([job], root)[0].status == "done" and CALLS == ["s"]


def test_results_of_another_code_version_are_refused_naming_both(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    manifest = json.loads((root / MANIFEST).read_text())
    (root / MANIFEST).write_text(json.dumps({**manifest, "code_version": "0.0.1-old"}))
    with pytest.raises(VersionMismatchError) as info:
        open_results(root, "unit", {"quick": True})
    assert "0.0.1-old" in str(info.value) and code_version() in str(info.value) and "--rerun" in str(info.value)


def test_rerun_clears_old_results_and_redoes_them(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    run_jobs(_jobs(1), root)
    manifest = json.loads((root / MANIFEST).read_text())
    (root / MANIFEST).write_text(json.dumps({**manifest, "code_version": "0.0.1-old"}))
    open_results(root, "unit", {"quick": True}, rerun=True)
    assert read_results(root) == []
    assert json.loads((root / MANIFEST).read_text())["code_version"] == code_version()


def test_quick_and_full_results_never_share_a_folder(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    with pytest.raises(ExperimentError, match="--quick results"):
        open_results(root, "unit", {"quick": False})
    with pytest.raises(ExperimentError, match="experiment 'unit'"):
        open_results(root, "other", {"quick": True})


def test_local_process_pool_runs_jobs_in_parallel_processes(tmp_path):
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    jobs = [Job(f"puma560/x{s}", kinematics_job, {"robot": "puma560", "level": s, "seeds": 1}) for s in (1.0, 1.2)]
    outcomes = run_jobs(jobs, root, RunnerConfig(workers=2))
    assert sorted(o.status for o in outcomes) == ["done", "done"]
    errors = {r["params"]["level"]: r["result"]["ik_fk_cm"] for r in read_results(root)}
    assert errors[1.2] > errors[1.0] + 10


def test_ray_without_ray_installed_says_what_to_do(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, installed or not
    with pytest.raises(RayUnavailableError, match="pip install ray"):
        run_jobs(_jobs(1), tmp_path, RunnerConfig(backend="ray"))
    assert main(["experiment", "networks", "--quick", "--ray", "--out", str(tmp_path / "n")]) == 1
    assert RAY_HINT in capsys.readouterr().err
    assert not (tmp_path / "n").exists()  # refused before anything was written


def test_an_unreachable_ray_address_suggests_local_mode(tmp_path, monkeypatch):
    fake = types.ModuleType("ray")

    def init(address=None, **kwargs):
        raise ConnectionError(f"could not connect to {address}")

    fake.init = init
    monkeypatch.setitem(sys.modules, "ray", fake)
    root = open_results(tmp_path / "r", "unit", {"quick": True})
    with pytest.raises(RayUnavailableError) as info:
        run_jobs(_jobs(1), root, RunnerConfig(backend="ray", ray_address="10.0.0.1:6379"))
    assert "10.0.0.1:6379" in str(info.value) and "local processes" in str(info.value)


def test_unknown_experiment_and_robot_names_list_the_valid_ones(tmp_path, capsys):
    with pytest.raises(UnknownNameError, match="sensitivity"):
        get_experiment("sensitivty")
    with pytest.raises(SystemExit):
        main(["experiment", "sensitivty"])
    err = capsys.readouterr().err
    assert all(name in err for name in list_experiments())
    assert main(["experiment", "sensitivity", "--quick", "--robot", "puma", "--out", str(tmp_path / "s")]) == 1
    err = capsys.readouterr().err
    assert "unknown robot 'puma'" in err and "puma560" in err and "rv6sl" in err
