"""`reach-stack bench profile`: where a training run's time goes (cProfile of the training loop).

Trains `--steps` env steps in a temporary run folder under cProfile (one evaluation episode and one
save at the end, so nearly all the time is the loop itself) and reports the cumulative time of each
stage of a training step, in seconds, ms per env step and as a share of the whole run. Stages nest:
`env step` includes `render`, `updates` includes the four stages after it. Updates start once the
replay holds `learning_starts` transitions, so short runs under-state their share.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import tempfile
import time
from pathlib import Path

from reach_stack.cli_args import (
    add_update_variant_options,
    parse_agent_overrides,
    positive_int,
    runtime_config,
)

# stage -> (end of the defining file's path, function names); the summed cumulative time of those functions.
# An env step is `apply` (the command, kinematics, reward) plus `observe` (the camera frame): `step` calls both,
# and rollout (the evaluations) calls them directly.
STAGES: dict[str, tuple[str, tuple[str, ...]]] = {
    "env step (render + kinematics + reward)": ("reach_stack/env.py", ("apply", "observe")),
    "  render (pybullet TinyRenderer)": ("hal/sim/scene.py", ("render",)),
    "act (greedy forward pass)": ("policies/agent.py", ("q_values",)),
    "updates": ("policies/agent.py", ("update",)),
    "  replay sampling": ("policies/replay.py", ("sample",)),
    "  loss (DrQ shift + forward passes)": ("policies/agent.py", ("_loss",)),
    "  backward": ("torch/_tensor.py", ("backward",)),
    "  optimizer step (Adam)": ("torch/optim/adam.py", ("step",)),
}


def stage_times(stats: pstats.Stats) -> dict[str, float]:
    """Cumulative seconds of each STAGES function in `stats` (0 when it never ran)."""
    found = dict.fromkeys(STAGES, 0.0)
    for (filename, _line, function), (_cc, _nc, _tt, cumulative, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        path = filename.replace("\\", "/")
        for stage, (suffix, names) in STAGES.items():
            if function in names and path.endswith(suffix):
                found[stage] += cumulative
    return found


def run(args: argparse.Namespace) -> int:
    """Profile one short training run and print the time per stage."""
    from reach_stack.train import TrainConfig, Trainer
    from robots.user_robot import robot_spec

    overrides = parse_agent_overrides(args.set)
    config = TrainConfig(robot=robot_spec(args.robot), targets=args.targets, steps=args.steps, seed=args.seed,
                         eval_every_steps=args.steps, eval_episodes=1, checkpoint_every_steps=args.steps,
                         save_replay=False, heldout_episodes=0)  # the profile is of training
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(config, Path(tmp) / "run", agent_overrides=overrides, runtime=runtime_config(args),
                          progress=False)
        profiler = cProfile.Profile()
        t0 = time.perf_counter()
        try:
            profiler.runcall(trainer.run_training)
        finally:
            wall = time.perf_counter() - t0
            trainer.close()
        learning_starts = trainer.agent_config.learning_starts
        tuning = trainer.agent.tuning
    times = stage_times(pstats.Stats(profiler))
    rows = [{"stage": stage.strip(), "seconds": round(s, 2), "ms_per_step": round(1000 * s / args.steps, 3),
             "share": round(s / wall, 3)} for stage, s in times.items()]
    summary = {"robot": args.robot, "targets": args.targets, "steps": args.steps, "threads": tuning.variant.threads,
               "updates": tuning.to_dict(),
               "learning_starts": learning_starts, "wall_s": round(wall, 2),
               "steps_per_s": round(args.steps / wall, 1), "stages": rows,
               "note": "cProfile adds overhead to every Python call; compare shares, not absolute speed"}
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{args.steps} env steps of {args.robot}/{args.targets} in {wall:.1f} s under cProfile "
          f"({summary['steps_per_s']} steps/s; updates from step {learning_starts})")
    print(f"  {tuning.describe()}")
    for stage, row in zip(STAGES, rows, strict=True):
        print(f"  {stage:<42} {row['seconds']:8.2f} s  {row['ms_per_step']:7.2f} ms/step  {100 * row['share']:5.1f} %")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench profile`."""
    parser = subparsers.add_parser("profile", help="where a training run's time goes (render, acting, updates)",
                                   description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560)")
    parser.add_argument("--targets", default="random", help="fixed, random or lattice (default random)")
    parser.add_argument("--steps", type=positive_int, default=4000, help="env steps to profile (default 4000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch threads (default: chosen for this CPU)")
    add_update_variant_options(parser)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="agent overrides")
    parser.add_argument("--json", action="store_true")
    parser.set_defaults(func=run)
