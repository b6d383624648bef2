"""`reach-stack bench updates` runs and reports its figures (a smoke test, not a timing test)."""

import json

import torch

from reach_stack.cli import main


def test_bench_updates_reports_positive_timings_as_json(capsys) -> None:
    threads = torch.get_num_threads()
    try:
        code = main(["bench", "updates", "--arch", "drl1", "--variants", "cl-fp32", "nchw-bf16",
                     "--threads", "1", "--iters", "1", "--json"])
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    records = json.loads(capsys.readouterr().out)
    assert [(r["arch"], r["variant"], r["batch"]) for r in records] == [("drl1", "cl-fp32", 32),
                                                                       ("drl1", "nchw-bf16", 32)]
    for r in records:
        assert all(r[k] > 0 for k in ("update_ms", "act_ms", "fwd_inference_ms", "fwd_no_grad_ms", "sample_ms"))
