"""`reach-stack bench updates`: DQN forward (act) and update timings per network and option.

For each network, batch size, memory format (NCHW / channels_last) and precision (float32 /
bfloat16 autocast of trunk + hidden layer) it times, as medians over `--iters` calls:
`update_ms` (one DQNAgent.update: replay sampling, Double DQN target, backward, Adam),
`act_ms` (one greedy DQNAgent.act, float32, under torch.inference_mode), and the bare batch-1
forward under torch.inference_mode vs torch.no_grad (`fwd_inference_ms`, `fwd_no_grad_ms`).
The `auto` row is the variant the agent chooses for this CPU (policies.update_variant), with what it
chose; every record names the CPU (model, torch's capability, native bfloat16 or not), and the table
says how far the chosen variant is from the fastest one timed. `--compile` adds torch.compile'd variants.
`--run DIR` times instead the updates of a run's saved
training state on its saved replay (a late state has subnormal Adam moments: `--keep-subnormals` shows
what they cost when the agent does not sweep them to zero, policies/numerics.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.agent import DQNAgent
from policies.checkpoint import load_replay, load_training_state, read_training_metadata
from policies.cpu import probe_cpu
from policies.networks import list_networks
from policies.numerics import count_subnormals, optimizer_moments, zero_subnormals_
from policies.observation import OBSERVATION_SPEC, Observation
from policies.presets import AgentConfig, get_preset
from policies.runtime import RuntimeConfig
from reach_stack.actions import make_action_set
from reach_stack.errors import ReachError
from reach_stack.runs import LEGACY_REPLAY, RunFolder
from reach_stack.train import AUX_DIM, REPLAY_KEY, stored_run_config, stored_runtime

EPISODE_STEPS = 75
WARMUP_CALLS = 5
FILL_STEPS = 600
N_ACTIONS = 6
VARIANTS: dict[str, RuntimeConfig] = {
    "auto": RuntimeConfig(),
    "nchw-fp32": RuntimeConfig(memory_format="nchw", precision="fp32"),
    "nchw-bf16": RuntimeConfig(memory_format="nchw", precision="bf16"),
    "cl-fp32": RuntimeConfig(memory_format="channels_last", precision="fp32"),
    "cl-bf16": RuntimeConfig(memory_format="channels_last", precision="bf16"),
}
"""The runtime settings of each variant (threads apart)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench updates`."""
    parser = subparsers.add_parser("updates", help="DQN update and act timings (ms) per network/option",
                                   description=__doc__.split("\n\n")[1] if __doc__ else None)
    parser.add_argument("--arch", choices=[*list_networks(), "all"], default="all",
                        help="network (default all)")
    parser.add_argument("--batch", type=int, nargs="+", default=[32], help="batch sizes (default 32)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads of every variant (default: the count the agent chooses for this CPU)")
    parser.add_argument("--iters", type=int, default=30, help="timed calls per figure (default 30)")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--compile", action="store_true", help="also time torch.compile'd networks")
    parser.add_argument("--run", type=Path, default=None, metavar="DIR",
                        help="time the updates of this run folder's saved training state and replay instead")
    parser.add_argument("--keep-subnormals", action="store_true",
                        help="do not sweep subnormal optimizer moments to zero (default: sweep where this CPU's "
                             "subnormal arithmetic is measured slow; policies/numerics.py, policies/cpu.py)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=run)


def _median_ms(call: Callable[[], object], iters: int) -> float:
    for _ in range(WARMUP_CALLS):
        call()
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def _filled_agent(arch: str, batch: int, threads: int | None, variant: RuntimeConfig, seed: int,
                  sweep_subnormals: bool | None = None) -> DQNAgent:
    """An agent whose replay holds FILL_STEPS random transitions (75-step episodes)."""
    config = dataclasses.replace(get_preset("fast"), network=arch, batch_size=batch,
                                 replay_capacity=FILL_STEPS + 2 * EPISODE_STEPS, learning_starts=batch)
    aux_dim = AUX_DIM if config.aux_weight > 0 else 0  # the preset's auxiliary head costs its share too
    agent = DQNAgent(config, N_ACTIONS, seed=seed, aux_dim=aux_dim, sweep_subnormals=sweep_subnormals,
                     runtime=dataclasses.replace(variant, threads=threads))
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(FILL_STEPS + 1, *OBSERVATION_SPEC.frame_shape), dtype=np.uint8)
    obs = np.repeat(frames[:1], OBSERVATION_SPEC.frames, axis=0)
    for t in range(FILL_STEPS):
        next_obs = np.concatenate([obs[1:], frames[t + 1][None]])
        last = (t + 1) % EPISODE_STEPS == 0
        aux = {"aux_obs": rng.normal(size=aux_dim), "aux_next": rng.normal(size=aux_dim)} if aux_dim else {}
        agent.replay.add(Observation(obs), int(rng.integers(N_ACTIONS)), float(rng.uniform(-1, 1)),
                         Observation(next_obs), False, last, **aux)
        obs = np.repeat(next_obs[-1:], OBSERVATION_SPEC.frames, axis=0) if last else next_obs
    return agent


def _measure(agent: DQNAgent, iters: int) -> dict[str, float]:
    obs = agent.replay.sample(1).obs[0].numpy()
    batch = torch.from_numpy(obs[None]).contiguous(memory_format=agent._memory_format)
    observation = Observation(obs)

    def forward(mode: Callable[[], Any]) -> Callable[[], None]:
        def call() -> None:
            with mode():
                agent.online(batch)
        return call

    return {
        "update_ms": _median_ms(agent.update, iters),
        "act_ms": _median_ms(lambda: agent.act(observation, 0, greedy=True), iters),
        "fwd_inference_ms": _median_ms(forward(torch.inference_mode), iters),
        "fwd_no_grad_ms": _median_ms(forward(torch.no_grad), iters),
        "sample_ms": _median_ms(lambda: agent.replay.sample(agent.config.batch_size), iters),
    }


def measure_all(archs: list[str], batches: list[int], threads: int | None, iters: int, variants: list[str],
                with_compile: bool = False, seed: int = 0,
                sweep_subnormals: bool | None = None) -> list[dict[str, Any]]:
    """One record per (network, batch, variant): timings in ms, the CPU, and for `auto` what it chose.
    Without `threads`, every variant runs with the thread count the agent chooses for this CPU."""
    cpu = probe_cpu().to_dict()
    records = []
    for arch in archs:
        for batch in batches:
            chosen = _filled_agent(arch, batch, threads, VARIANTS["auto"], seed, sweep_subnormals)
            n_threads = chosen.tuning.variant.threads
            for name in variants:
                agent = chosen if name == "auto" else _filled_agent(arch, batch, n_threads, VARIANTS[name], seed,
                                                                  sweep_subnormals)
                record = {"arch": arch, "batch": batch, "variant": name, "threads": n_threads, "cpu": cpu,
                          **_measure(agent, iters)}
                if name == "auto":
                    record["chosen"] = agent.tuning.to_dict()
                records.append(record)
                if with_compile:
                    records.append({**_compiled_record(agent, arch, batch, name, n_threads, iters), "cpu": cpu})
    return records


def auto_gap(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (network, batch): the variant `auto` chose, its update time and how far it is from the fastest
    fixed variant timed [%] (positive: slower)."""
    out = []
    for r in records:
        if r["variant"] != "auto" or "update_ms" not in r:
            continue
        fixed = [o for o in records if o["arch"] == r["arch"] and o["batch"] == r["batch"]
                 and o["variant"] in VARIANTS and o["variant"] != "auto" and "update_ms" in o]
        if not fixed:
            continue
        fastest = min(fixed, key=lambda o: o["update_ms"])
        out.append({"arch": r["arch"], "batch": r["batch"], "chosen": r["chosen"]["variant"],
                    "chosen_ms": r["update_ms"], "fastest": fastest["variant"], "fastest_ms": fastest["update_ms"],
                    "gap_pct": round(100 * (r["update_ms"] / fastest["update_ms"] - 1), 1)})
    return out


def _compiled_record(agent: DQNAgent, arch: str, batch: int, name: str, threads: int,
                     iters: int) -> dict[str, Any]:
    record: dict[str, Any] = {"arch": arch, "batch": batch, "variant": f"{name}+compile", "threads": threads}
    torch._dynamo.config.recompile_limit = 64  # one graph per grad mode and input layout
    try:
        agent.online.compile()  # forward: acting
        for net in (agent.online, agent.target):  # the update's entry points (DQNAgent._loss)
            net.features_of_pixels = torch.compile(net.features_of_pixels)
        record.update(_measure(agent, iters))
    except Exception as exc:  # compile needs a C++ toolchain; report instead of failing the bench
        record["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
    return record


def run_state_agent(run_dir: Path, threads: int | None, sweep_subnormals: bool | None = None) -> DQNAgent:
    """The agent of a run folder's saved training state, with its saved replay (the folder is only read).

    Raises ReachError for a folder without a training state or replay, CheckpointError for a bad file.
    """
    folder = RunFolder(run_dir)
    if not folder.training_state.is_file():
        raise ReachError(f"{run_dir} holds no training state (state/training.pt): pass a run folder that has saved")
    meta = read_training_metadata(folder.training_state)
    replay_name = meta.extra.get(REPLAY_KEY, LEGACY_REPLAY)
    if replay_name is None or not folder.replay_file(replay_name).is_file():
        raise ReachError(f"{run_dir} was saved without its replay: there is nothing to sample updates from")
    stored = folder.read_config({"agent": AgentConfig}, upgrade=stored_run_config)
    config = AgentConfig(**stored["agent"])
    agent = DQNAgent(config, meta.n_actions, aux_dim=AUX_DIM if config.aux_weight > 0 else 0,
                     observation=meta.observation, sweep_subnormals=sweep_subnormals,
                     runtime=dataclasses.replace(stored_runtime(stored), threads=threads),
                     stop_action=make_action_set(meta.action_set).stop_index)
    agent.replay = load_replay(folder.replay_file(replay_name))  # before the state: it restores the sampler
    load_training_state(folder.training_state, agent)
    return agent


def measure_run_state(run_dir: Path, threads: int | None, iters: int,
                      sweep_subnormals: bool | None = None) -> dict[str, Any]:
    """Update and Adam-step timings [ms] of a run's saved state, and the share of its Adam first moments
    that are subnormal (below float32's smallest normal, 1.2e-38)."""
    agent = run_state_agent(run_dir, threads, sweep_subnormals)
    moments = [s["exp_avg"] for s in agent.optimizer.state.values() if "exp_avg" in s]
    subnormal = count_subnormals(moments)
    record = {"run": str(run_dir), "env_steps": agent.env_steps, "threads": agent.tuning.variant.threads,
              "cpu": probe_cpu().to_dict(), "variant": agent.tuning.variant.name,
              "subnormals_swept": agent.sweep_subnormals,
              "subnormal_moment_share": round(subnormal / max(sum(m.numel() for m in moments), 1), 4),
              "update_ms": _median_ms(agent.update, iters)}
    # Adam steps on zero gradients: the moments keep decaying, as those of weights a ReLU keeps idle do
    for p in agent._trained_parameters():
        p.grad = torch.zeros_like(p)
    if agent.sweep_subnormals:  # as the agent's updates would have by now
        zero_subnormals_(optimizer_moments(agent.optimizer))
    record["adam_step_ms"] = _median_ms(agent.optimizer.step, iters)
    return record


def run(args: argparse.Namespace) -> int:
    """Entry point of `bench updates`."""
    if args.run is not None:
        if args.compile or args.arch != "all" or args.batch != [32] or args.variants != list(VARIANTS):
            raise ReachError("--run times the run's own network and settings: drop --arch, --batch, --variants "
                             "and --compile")
        record = measure_run_state(args.run, args.threads, args.iters, False if args.keep_subnormals else None)
        if args.json:
            print(json.dumps(record, indent=2))
        else:
            print(f"CPU: {probe_cpu().describe()}")
            print(f"{record['run']} at {record['env_steps']} env steps, {record['variant']}, {record['threads']} "
                  "threads, subnormals "
                  f"{'swept' if record['subnormals_swept'] else 'kept'}: update {record['update_ms']:.2f} ms, "
                  f"Adam step {record['adam_step_ms']:.2f} ms; subnormal Adam moments "
                  f"{100 * record['subnormal_moment_share']:.1f} %")
        return 0
    archs = list_networks() if args.arch == "all" else [args.arch]
    records = measure_all(archs, args.batch, args.threads, args.iters, args.variants, args.compile,
                          sweep_subnormals=False if args.keep_subnormals else None)
    gaps = auto_gap(records)
    if args.json:
        print(json.dumps({"cpu": probe_cpu().to_dict(), "records": records, "auto": gaps}, indent=2))
        return 0
    print(f"CPU: {probe_cpu().describe()}; torch {torch.__version__}")
    print(f"{'arch':6} {'batch':>5} {'variant':22} {'threads':>7} {'update ms':>10} {'act ms':>8} "
          f"{'fwd inference':>13} {'fwd no_grad':>11} {'sample ms':>9}")
    for r in records:
        name = f"auto ({r['chosen']['variant']})" if "chosen" in r else r["variant"]
        if "error" in r:
            print(f"{r['arch']:6} {r['batch']:>5} {name:22} {r['error']}")
            continue
        print(f"{r['arch']:6} {r['batch']:>5} {name:22} {r['threads']:>7} {r['update_ms']:10.2f} "
              f"{r['act_ms']:8.3f} {r['fwd_inference_ms']:13.3f} {r['fwd_no_grad_ms']:11.3f} {r['sample_ms']:9.2f}")
    for g in gaps:
        print(f"{g['arch']} batch {g['batch']}: auto chose {g['chosen']} ({g['chosen_ms']:.2f} ms); the fastest "
              f"fixed variant, {g['fastest']}, took {g['fastest_ms']:.2f} ms: {g['gap_pct']:+.1f} %")
    return 0
