"""`reach-stack bench train`: wall-clock time to an evaluation-success goal, and training throughput.

Tasks: `fixed` (the paper's fixed target, goal 100 % success) and `random` (continuous random
targets with the fine action set, goal 95 %). Each run trains in a temporary (or given) run
folder with `stop_at_success`, so the figure is the training wall-clock until the training-time
evaluation (its own seed stream) first met the goal; evaluation time is reported separately and excluded.
The success that counts is then measured on a held-out evaluation after training (the run seed's HELDOUT
stream, which nothing during training saw; `reach_stack.seeds`), greedy and guarded. Success is the policy's
own stop within 2 cm; `--oracle-stop` measures the paper's protocol (episodes end on the simulator's true
distance) instead. Every run names the
CPU it ran on and the update variant the agent chose there (policies.update_variant); `--precision`,
`--memory-format` and `--threads` force one, to compare.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
from collections.abc import Iterator
from pathlib import Path

from reach_stack.cli_args import (
    add_update_variant_options,
    magnification,
    nonneg_int,
    parse_agent_overrides,
    positive_int,
    runtime_config,
)
from reach_stack.scene_objects import RIGS

TASKS = {
    "fixed": {"targets": "fixed", "goal": 1.0, "steps": 30_000, "eval_every": 1000, "eval_episodes": 1},
    "random": {"targets": "random", "goal": 0.95, "steps": 300_000, "eval_every": 5000, "eval_episodes": 100},
}


def run(args: argparse.Namespace) -> int:
    """Train to the goal and print time-to-goal and steps/s."""
    from policies.cpu import probe_cpu
    from reach_stack.train import TrainConfig, Trainer
    from robots.user_robot import resolve_robot, robot_spec

    task = TASKS[args.task]
    robot = robot_spec(args.robot)
    overrides = parse_agent_overrides(args.set)
    results = []
    for seed in args.seeds:
        with _run_folder(args.out, f"{args.task}-{resolve_robot(robot).name}-s{seed}") as out:
            config = TrainConfig(robot=robot, targets=task["targets"], steps=args.steps or task["steps"],
                                 seed=seed, preset=args.preset, eval_every_steps=task["eval_every"],
                                 eval_episodes=task["eval_episodes"], checkpoint_every_steps=10_000,
                                 stop_at_success=task["goal"], goal_policy=args.goal_policy,
                                 success_bonus=args.success_bonus, joint_input=args.joint_input, zoom=args.zoom,
                                 terminate_on_success=args.oracle_stop, rig=args.rig,
                                 heldout_episodes=args.heldout_episodes)
            trainer = Trainer(config, out, agent_overrides=overrides, runtime=runtime_config(args),
                              progress=not args.json)
            tuning = trainer.agent.tuning
            if not args.json:
                print(tuning.describe(), flush=True)
            try:
                result = trainer.run_training()
            finally:
                trainer.close()
        results.append({
            "seed": seed, "reached_goal": result.reached_goal_at_step is not None,
            "steps_to_goal": result.reached_goal_at_step, "train_wall_s_to_goal": round(result.train_wall_s, 1),
            "wall_s_incl_eval": round(result.wall_s, 1),
            "eval_wall_s": round(result.wall_s - result.train_wall_s, 1),
            "heldout": result.heldout,
            "heldout_success": result.heldout.get("greedy", {}).get("success_rate"),
            "heldout_guarded_success": result.heldout.get("guarded", {}).get("success_rate"),
            "steps_per_s": round(result.env_steps / max(result.train_wall_s, 1e-9), 1),
            "last_eval_success": result.last_eval.get("success_rate"),
            "last_eval_guarded_success": result.last_eval.get("guarded_success_rate"),
            "run_dir": str(result.run_dir) if args.out else None,
            "updates": {k: v for k, v in tuning.to_dict().items() if k != "cpu"},
        })
    summary = {"task": args.task, "robot": args.robot, "preset": args.preset, "goal": task["goal"],
               "episode_end": "the simulator oracle" if args.oracle_stop else "the policy's stop",
               "goal_policy": args.goal_policy, "cpu": probe_cpu().to_dict(), "runs": results}
    if args.json:
        print(json.dumps(summary))
    else:
        for r in results:
            status = f"goal at {r['steps_to_goal']} steps" if r["reached_goal"] else "goal NOT reached"
            print(f"seed {r['seed']}: {status} (training-time evaluation), training wall-clock "
                  f"{r['train_wall_s_to_goal']} s, evaluation {r['eval_wall_s']} s, {r['steps_per_s']} env steps/s "
                  f"[{r['updates']['variant']}, {r['updates']['threads']} threads]")
            if r["heldout"]:
                print(f"  held-out ({r['heldout']['greedy']['seed_stream']}, {r['heldout']['greedy']['episodes']} "
                      f"episodes, ended at {summary['episode_end']}): greedy {r['heldout_success']:.0%}, "
                      f"guarded {r['heldout_guarded_success']:.0%}")
        print(f"CPU: {probe_cpu().describe()}")
    return 0


@contextlib.contextmanager
def _run_folder(out: str | None, name: str) -> Iterator[Path]:
    """`out`/`name`, kept; or, without `out`, a temporary folder removed afterwards (a random-target
    run's replay file alone is ~700 MB)."""
    if out:
        yield Path(out) / name
        return
    with tempfile.TemporaryDirectory(prefix=f"reach-stack-bench-{name}-") as tmp:
        yield Path(tmp) / "run"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench train`."""
    parser = subparsers.add_parser("train", help="time to an evaluation-success goal (fixed or random targets)")
    parser.add_argument("--task", choices=sorted(TASKS), default="fixed", help="fixed (100 %%) or random (95 %%)")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default: puma560)")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--seeds", type=nonneg_int, nargs="+", default=[0], help="one run per seed (default 0)")
    parser.add_argument("--steps", type=positive_int, default=None, help="step budget (default: the task's)")
    parser.add_argument("--success-bonus", type=float, default=0.0)
    parser.add_argument("--joint-input", action="store_true",
                        help="the policy also reads its joint angles (as the shipped policies do)")
    parser.add_argument("--zoom", type=magnification, default=None, metavar="X",
                        help="a zoomed view of the target beside each frame, magnified X times (train --zoom)")
    parser.add_argument("--goal-policy", choices=["greedy", "guarded"], default="greedy",
                        help="the evaluation the goal is judged on: the plain greedy policy (default) or the same "
                             "behind the revisit guard, as `reach-stack eval` runs it (both are in eval.csv)")
    parser.add_argument("--oracle-stop", action="store_true",
                        help="episodes end, as successes, on the simulator's true distance (the paper's protocol) "
                             "instead of the policy's stop")
    parser.add_argument("--rig", default="classic-v1", choices=sorted(RIGS),
                        help="how target and tool marker look (default classic-v1; docs/rig.md)")
    parser.add_argument("--heldout-episodes", type=nonneg_int, default=100,
                        help="episodes of the held-out evaluation after training (default 100)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="agent overrides")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch threads (default: chosen for this CPU)")
    add_update_variant_options(parser)
    parser.add_argument("--out", default=None, help="keep the run folders here (default: temporary, removed)")
    parser.add_argument("--json", action="store_true")
    parser.set_defaults(func=run)
