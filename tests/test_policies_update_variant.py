"""The update variant chosen for the CPU (policies.update_variant, policies.cpu): the rules with the CPU probe
and the timer stubbed, the cache, and that the variants agree on the shipped policy's greedy actions."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from policies import update_variant as uv
from policies.cpu import CpuInfo, probe_cpu
from policies.networks import scaled_pixels
from policies.update_variant import (
    UpdateVariant,
    UpdateVariantCache,
    VariantRequest,
    choose_update_tuning,
)

EMULATED = CpuInfo(model="AMD EPYC", machine="x86_64", capability="AVX2", native_bf16=False,
                   bf16_detail="bfloat16 emulated: no AVX512-BF16 or AMX", cores=2, torch_version="2.13.0",
                   subnormal_ratio=1.0)
NATIVE = dataclasses.replace(EMULATED, model="Xeon with AMX", capability="AVX512", native_bf16=True,
                             bf16_detail="native bfloat16: AMX", subnormal_ratio=9.0)
UNKNOWN = dataclasses.replace(EMULATED, model="Some ARM", machine="riscv64", capability="DEFAULT", native_bf16=None,
                              bf16_detail="no bfloat16 probe for riscv64")
REQUEST = VariantRequest(network="drl1", n_actions=6, batch_size=32)
REAL_MACHINE_LOAD = uv.machine_load  # the autouse fixture below stubs it


class FakeTimer:
    """A trial timer with set times [s] per variant (by name; threads scale it), recording what it timed."""

    def __init__(self, seconds: dict[str, float]) -> None:
        self.seconds = seconds
        self.timed: list[UpdateVariant] = []

    def __call__(self, request: VariantRequest, variants: list[UpdateVariant]) -> dict[UpdateVariant, float]:
        self.timed.extend(variants)
        return {v: self.seconds[v.name] / (1 + 0.5 * (v.threads - 1)) for v in variants}


@pytest.fixture
def cache(tmp_path) -> UpdateVariantCache:
    return UpdateVariantCache(tmp_path / "update-variants.json")


@pytest.fixture(autouse=True)
def idle_machine(monkeypatch) -> None:
    monkeypatch.setattr(uv, "machine_load", lambda cores: 0.0)
    monkeypatch.setattr(uv, "_CHOSEN", {})  # each test starts as a new process would


def test_emulated_bf16_is_never_timed_and_float32_is_chosen(cache) -> None:
    timer = FakeTimer({"cl-fp32": 0.027, "nchw-fp32": 0.035, "cl-bf16": 0.001, "nchw-bf16": 0.001})
    tuning = choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache)
    assert not tuning.variant.bf16 and all(not v.bf16 for v in timer.timed)
    assert tuning.variant == UpdateVariant(bf16=False, channels_last=True, threads=2)
    assert tuning.source == "trial" and any("emulated" in r for r in tuning.reasons)


def test_native_bf16_is_timed_against_float32_and_the_fastest_kept(cache) -> None:
    timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.014, "nchw-bf16": 0.025})
    tuning = choose_update_tuning(REQUEST, cpu=NATIVE, measure=timer, cache=cache)
    assert {v.name for v in timer.timed} == {"cl-fp32", "nchw-fp32", "cl-bf16", "nchw-bf16"}
    assert tuning.variant.name == "cl-bf16" and tuning.trial_ms["cl-bf16/2"] == pytest.approx(14 / 1.5)
    slower_bf16 = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.024, "nchw-bf16": 0.025})
    other = UpdateVariantCache(cache.path.with_name("other.json"))
    assert choose_update_tuning(REQUEST, cpu=NATIVE, measure=slower_bf16, cache=other).variant.name == "cl-fp32"


def test_an_unknown_cpu_times_bf16_too(cache) -> None:
    timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.018, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    tuning = choose_update_tuning(REQUEST, cpu=UNKNOWN, measure=timer, cache=cache)
    assert any(v.bf16 for v in timer.timed) and tuning.variant.name == "nchw-fp32"


def test_the_thread_count_is_timed_for_the_fastest_variant_only(cache) -> None:
    timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    tuning = choose_update_tuning(REQUEST, cpu=dataclasses.replace(EMULATED, cores=12), measure=timer, cache=cache)
    assert sorted(v.threads for v in timer.timed if v.name == "cl-fp32") == [1, 2, 4, 8, 12, 12]
    assert {v.threads for v in timer.timed if v.name == "nchw-fp32"} == {12}
    assert tuning.variant.threads == 12
    assert uv._thread_candidates(64) == [1, 2, 4, 8, 16] and uv._thread_candidates(1) == [1]


def test_explicit_fields_are_kept_without_a_trial(cache) -> None:
    timer = FakeTimer({})
    request = dataclasses.replace(REQUEST, bf16=False, channels_last=False, threads=3, sweep_subnormals=True)
    tuning = choose_update_tuning(request, cpu=NATIVE, measure=timer, cache=cache)
    assert tuning.variant == UpdateVariant(bf16=False, channels_last=False, threads=3) and tuning.sweep_subnormals
    assert timer.timed == [] and tuning.source == "given" and not cache.path.exists()


def test_bf16_asked_for_on_an_emulating_cpu_is_kept_with_a_warning(cache, caplog) -> None:
    request = dataclasses.replace(REQUEST, bf16=True, channels_last=True, threads=2)
    with caplog.at_level(logging.WARNING, logger="policies.update_variant"):
        tuning = choose_update_tuning(request, cpu=EMULATED, measure=FakeTimer({}), cache=cache)
    assert tuning.variant.bf16 and "several times slower" in caplog.text and "--precision auto" in caplog.text


def test_bf16_that_this_torch_cannot_run_falls_back_to_float32_and_says_so(cache, caplog, monkeypatch) -> None:
    monkeypatch.setattr(uv, "bf16_runs", lambda: False)
    request = dataclasses.replace(REQUEST, bf16=True, channels_last=True, threads=2)
    with caplog.at_level(logging.WARNING, logger="policies.update_variant"):
        tuning = choose_update_tuning(request, cpu=NATIVE, measure=FakeTimer({}), cache=cache)
    assert not tuning.variant.bf16 and "using float32 instead" in caplog.text
    assert any("cannot run it" in r for r in tuning.reasons)


def test_the_subnormal_sweep_follows_the_measured_slowness_unless_configured(cache) -> None:
    timer = FakeTimer({"cl-fp32": 0.02, "nchw-fp32": 0.03, "cl-bf16": 0.01, "nchw-bf16": 0.02})
    assert choose_update_tuning(REQUEST, cpu=NATIVE, measure=timer, cache=cache).sweep_subnormals  # 9x slower
    assert not choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache).sweep_subnormals  # 1x
    off = dataclasses.replace(REQUEST, sweep_subnormals=False)
    assert not choose_update_tuning(off, cpu=NATIVE, measure=timer, cache=cache).sweep_subnormals


def test_a_trial_is_cached_per_cpu_and_request(cache) -> None:
    timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    first = choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache)
    timed = len(timer.timed)
    uv._CHOSEN.clear()  # a later process reads the file
    again = choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache)
    assert again.variant == first.variant and again.source == "cache" and len(timer.timed) == timed
    choose_update_tuning(dataclasses.replace(REQUEST, batch_size=64), cpu=EMULATED, measure=timer, cache=cache)
    choose_update_tuning(REQUEST, cpu=dataclasses.replace(EMULATED, torch_version="9.9"), measure=timer, cache=cache)
    assert len(timer.timed) == 3 * timed  # another batch size and another torch are timed anew
    assert len(json.loads(cache.path.read_text())["entries"]) == 3


def test_one_process_keeps_its_choice_whatever_the_cache_file_says_later(cache) -> None:
    timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    first = choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache)
    cache.path.unlink()
    again = choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache)
    assert again.variant == first.variant and again.source == "cache" and not cache.path.exists()


def test_a_trial_on_a_busy_machine_is_timed_again_by_an_idle_start(cache, monkeypatch) -> None:
    monkeypatch.setattr(uv, "machine_load", lambda cores: 1.2)
    busy_timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    tuning = choose_update_tuning(REQUEST, cpu=EMULATED, measure=busy_timer, cache=cache)
    assert tuning.variant.name == "cl-fp32" and "busy" in tuning.reasons[0]
    assert json.loads(cache.path.read_text())["entries"].popitem()[1]["load_per_core"] == 1.2
    monkeypatch.setattr(uv, "_CHOSEN", {})  # a later process, still busy: the cached trial is used
    assert choose_update_tuning(REQUEST, cpu=EMULATED, measure=busy_timer, cache=cache).source == "cache"
    monkeypatch.setattr(uv, "_CHOSEN", {})  # a later process on an idle machine: timed again, and replaced
    monkeypatch.setattr(uv, "machine_load", lambda cores: 0.1)
    idle_timer = FakeTimer({"cl-fp32": 0.030, "nchw-fp32": 0.020, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    retimed = choose_update_tuning(REQUEST, cpu=EMULATED, measure=idle_timer, cache=cache)
    assert retimed.source == "trial" and retimed.variant.name == "nchw-fp32"
    assert json.loads(cache.path.read_text())["entries"].popitem()[1]["load_per_core"] == 0.1


@pytest.mark.parametrize("content", ["{not json", "[]", '{"format": "other", "version": 1, "entries": {}}',
                                     '{"format": "reach-stack-update-variants", "version": 1, "entries": []}'])
def test_a_corrupt_cache_file_is_ignored_with_a_warning_and_rebuilt(cache, caplog, content) -> None:
    cache.path.write_text(content)
    timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    with caplog.at_level(logging.WARNING, logger="policies.update_variant"):
        tuning = choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache)
    assert tuning.source == "trial" and "corrupt" in caplog.text and "rebuilt" in caplog.text
    assert json.loads(cache.path.read_text())["format"] == "reach-stack-update-variants"
    uv._CHOSEN.clear()  # a later process reads the rebuilt file
    assert choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache).source == "cache"


def test_a_malformed_cache_entry_is_timed_again(cache, caplog) -> None:
    timer = FakeTimer({"cl-fp32": 0.020, "nchw-fp32": 0.030, "cl-bf16": 0.3, "nchw-bf16": 0.3})
    choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache)
    data = json.loads(cache.path.read_text())
    for entry in data["entries"].values():
        entry["threads"] = "many"
    cache.path.write_text(json.dumps(data))
    uv._CHOSEN.clear()  # a later process
    with caplog.at_level(logging.WARNING, logger="policies.update_variant"):
        assert choose_update_tuning(REQUEST, cpu=EMULATED, measure=timer, cache=cache).source == "trial"
    assert "malformed" in caplog.text


def test_the_real_trial_times_each_candidate() -> None:
    seconds = uv.time_trial_updates(REQUEST, [UpdateVariant(False, True, 1), UpdateVariant(False, False, 1)])
    assert set(seconds) == {UpdateVariant(False, True, 1), UpdateVariant(False, False, 1)}
    assert all(0 < s < 5 for s in seconds.values())


def test_this_cpu_is_probed_with_a_model_name_and_a_bf16_verdict() -> None:
    cpu = probe_cpu()
    assert cpu.model and cpu.capability and cpu.cores >= 1 and cpu.subnormal_ratio > 0
    assert cpu.native_bf16 in (True, False, None) and cpu.bf16_detail
    assert cpu.torch_version == torch.__version__ and cpu.model in cpu.cache_key


# -- results do not depend on the choice beyond float rounding --------------------------------------

Q_TOLERANCE = {False: 1e-4, True: 0.03}
"""Largest |Q - Q_fp32,NCHW| allowed on the shipped policy's frames (Q spans ~0.8..5.5 there): float32 in either
memory format differs by summation order only; bfloat16 keeps 8 significant bits (2^-8 relative: 0.02 at Q=5.5;
measured 0.015)."""


@pytest.fixture(scope="module")
def shipped_frames():
    """The shipped puma560 policy and 128 observations of it: 8 random-target episodes of random actions."""
    from policies.checkpoint import load_checkpoint
    from reach_stack.env import ReachEnv
    from reach_stack.policy_files import policy_env_config

    checkpoint = load_checkpoint(Path(__file__).parent / "policies" / "puma560-oracle.pt")
    env = ReachEnv(robot="puma560", config=policy_env_config(checkpoint.metadata, "random", oracle_stop=True))
    rng = np.random.default_rng(1)
    pixels, joints = [], []
    try:
        for episode in range(8):
            obs, _ = env.reset(seed=900_000 + episode)
            for _ in range(16):
                pixels.append(obs["pixels"])
                joints.append(obs["joints"])
                obs, *_ = env.step(int(rng.integers(env.action_space.n)))
    finally:
        env.close()
    return checkpoint, torch.from_numpy(np.stack(pixels)), torch.from_numpy(np.stack(joints)).float()


@pytest.mark.parametrize("variant", ["nchw-bf16", "cl-fp32", "cl-bf16"])
def test_every_variant_takes_the_same_greedy_actions_within_the_stated_tolerance(shipped_frames, variant) -> None:
    checkpoint, pixels, joints = shipped_frames
    bf16, channels_last = variant.endswith("bf16"), variant.startswith("cl")

    def q_values(bf16: bool, channels_last: bool) -> torch.Tensor:
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        net = checkpoint.build_network().to(memory_format=fmt)
        with torch.inference_mode():
            return net.q_of_pixels(scaled_pixels(pixels.contiguous(memory_format=fmt), bf16), bf16, joints).float()

    reference, q = q_values(False, False), q_values(bf16, channels_last)
    tolerance = Q_TOLERANCE[bf16]
    assert (q - reference).abs().max().item() <= tolerance
    top_two = reference.topk(2, dim=1).values
    clear = (top_two[:, 0] - top_two[:, 1]) > 2 * tolerance  # a tie within the rounding may go either way
    assert clear.float().mean() > 0.75  # most frames have a clear best action (84 % at bfloat16's tolerance)
    assert torch.equal(q.argmax(dim=1)[clear], reference.argmax(dim=1)[clear])
    assert (q.argmax(dim=1) == reference.argmax(dim=1)).float().mean() >= 0.95  # ties included (measured: all)


def test_machine_load_is_the_busy_share_of_the_cpus_while_this_process_waits(monkeypatch) -> None:
    ticks = iter([(1000, 150), (1150, 250)])  # 100 busy ticks of 150 in the window
    monkeypatch.setattr(uv, "_cpu_jiffies", lambda: next(ticks))
    monkeypatch.setattr(uv.time, "sleep", lambda seconds: None)
    assert REAL_MACHINE_LOAD(2) == pytest.approx(100 / 150)


def test_the_cpu_ticks_are_read_from_proc_stat_as_all_and_busy(monkeypatch, tmp_path) -> None:
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 800 50 0 0 0 0 0\ncpu0 1 2 3 4\n")  # user nice system idle iowait ...
    monkeypatch.setattr(uv, "PROC_STAT", stat)
    assert uv._cpu_jiffies() == (1000, 150)
    monkeypatch.setattr(uv, "PROC_STAT", tmp_path / "absent")
    assert uv._cpu_jiffies() is None
