"""`reach-stack bench env`: environment steps per second, one process and N processes."""

from __future__ import annotations

import argparse
import json
import time

import gymnasium
import numpy as np

from reach_stack import ENV_ID


def _make(robot: str, targets: str):
    return lambda: gymnasium.make(ENV_ID, robot=robot, targets=targets, terminate_on_success=False)


def measure_single(robot: str, targets: str, steps: int, seed: int) -> float:
    """Steps/s of one env in this process, random actions, resets included."""
    env = _make(robot, targets)()
    env.reset(seed=seed)
    env.action_space.seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def measure_vector(robot: str, targets: str, n_envs: int, steps: int, seed: int) -> float:
    """Total steps/s of `n_envs` envs in worker processes (gymnasium AsyncVectorEnv)."""
    envs = gymnasium.vector.AsyncVectorEnv([_make(robot, targets)] * n_envs, shared_memory=True)
    envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    n_actions = int(envs.single_action_space.n)
    envs.step(rng.integers(0, n_actions, n_envs))  # warm-up
    rounds = max(1, steps // n_envs)
    start = time.perf_counter()
    for _ in range(rounds):
        envs.step(rng.integers(0, n_actions, n_envs))
    rate = rounds * n_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def run(args: argparse.Namespace) -> int:
    """Print (or emit as JSON) the env throughput figures."""
    single = measure_single(args.robot, args.targets, args.steps, args.seed)
    result = {"robot": args.robot, "steps": args.steps, "single_process_steps_per_s": round(single, 1)}
    if args.envs > 1:
        result[f"{args.envs}_processes_steps_per_s"] = round(
            measure_vector(args.robot, args.targets, args.envs, args.steps, args.seed), 1
        )
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>28}: {value}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench env`."""
    parser = subparsers.add_parser("env", help="environment steps per second (render + step)")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560)")
    parser.add_argument("--targets", default="random", help="target mode (default: random)")
    parser.add_argument("--envs", type=int, default=2, help="processes for the vector-env figure (default 2)")
    parser.add_argument("--steps", type=int, default=2000, help="steps to time (default 2000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
