"""`reach-stack bench updates` runs and reports its figures (a smoke test, not a timing test)."""

import json
import shutil

import torch

from policies.cpu import probe_cpu
from reach_stack.cli import main


def test_bench_updates_reports_positive_timings_as_json(capsys) -> None:
    threads = torch.get_num_threads()
    try:
        code = main(["bench", "updates", "--arch", "drl1", "--variants", "auto", "cl-fp32", "nchw-bf16",
                     "--threads", "1", "--iters", "1", "--json"])
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    records = report["records"]
    assert [(r["arch"], r["variant"], r["batch"]) for r in records] == [("drl1", "auto", 32), ("drl1", "cl-fp32", 32),
                                                                       ("drl1", "nchw-bf16", 32)]
    for r in records:
        assert all(r[k] > 0 for k in ("update_ms", "act_ms", "fwd_inference_ms", "fwd_no_grad_ms", "sample_ms"))
        assert r["cpu"]["model"] and r["cpu"]["capability"] and r["threads"] == 1  # every figure names its CPU
    chosen = records[0]["chosen"]
    assert chosen["threads"] == 1 and chosen["variant"] in ("cl-fp32", "nchw-fp32", "cl-bf16", "nchw-bf16")
    [gap] = report["auto"]
    assert gap["chosen"] == chosen["variant"] and gap["fastest"] in ("cl-fp32", "nchw-bf16")
    assert gap["gap_pct"] == round(100 * (records[0]["update_ms"] / gap["fastest_ms"] - 1), 1)


def test_bench_updates_of_a_saved_run_state_leaves_the_folder_as_it_was(tiny_run, tmp_path, capsys) -> None:
    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)  # a finished default tiny run (300 steps)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()  # anything printed before the bench
    threads = torch.get_num_threads()
    try:
        code = main(["bench", "updates", "--run", str(out), "--threads", "1", "--iters", "2", "--json"])
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    record = json.loads(capsys.readouterr().out)
    assert record["env_steps"] == 300 and record["threads"] == 1 and record["cpu"]["model"]
    assert record["subnormals_swept"] is probe_cpu().slow_subnormals  # swept where this CPU's subnormals are slow
    assert record["update_ms"] > 0 and record["adam_step_ms"] > 0 and 0 <= record["subnormal_moment_share"] <= 1
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before


def test_bench_updates_of_a_folder_without_a_state_says_what_to_pass(tmp_path, capsys) -> None:
    assert main(["bench", "updates", "--run", str(tmp_path)]) == 1
    assert "holds no training state" in capsys.readouterr().err
