"""`reach-stack eval`: success at the policy's own stop, how episodes ended, final distances, with an MP4
and a filmstrip.

Episodes end when the policy stops (or at the step limit); the simulator's true distance only scores them.
`--oracle-stop` ends them when that distance falls below the threshold instead (the paper's protocol, for
policy files without a stop action). Without `--seed` the episodes come from the CLI's own seed stream
(`reach_stack.seeds`), which no training run draws from.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reach_stack.cli_args import nonneg_int, positive_float, positive_int, unit_float


def run(args: argparse.Namespace) -> int:
    """Evaluate a checkpoint (or the shipped policy) on fresh seeds and print the figures."""
    from hal.open_arm import ArmSpec, open_arm
    from policies.policy import EpsilonPolicy, Policy
    from reach_stack.env import ReachEnv
    from reach_stack.evaluate import evaluate
    from reach_stack.media import write_filmstrip, write_mp4
    from reach_stack.policy_files import (
        checkpoint_policy,
        load_policy,
        policy_env_config,
        revisit_guarded,
        training_seed_overlap,
    )
    from reach_stack.seeds import Purpose, SeedStream
    from robots.description import scaled
    from robots.user_robot import resolve_robot

    desc = resolve_robot(args.robot)  # a catalogue name or a user robot config
    checkpoint = load_policy(args.policy, desc.name)
    meta = checkpoint.metadata
    scale = args.link_scale if args.link_scale is not None else meta.link_scale
    if scale != 1.0:
        desc = scaled(desc, scale)
    config = policy_env_config(meta, args.targets, oracle_stop=args.oracle_stop)  # refused before the arm opens
    stream = SeedStream(Purpose.CLI, 0) if args.seed is None else SeedStream.explicit(args.seed)
    overlap = training_seed_overlap(meta, stream.seeds(args.episodes))
    if overlap:
        print(f"warning: {overlap}", file=sys.stderr)
    env = ReachEnv(arm=open_arm(desc, ArmSpec(backend="sim", motion="direct")), config=config)
    try:
        greedy = checkpoint_policy(checkpoint)
        guard = revisit_guarded(greedy, env) if args.revisit_guard else None
        policy: Policy = guard or greedy
        if args.epsilon > 0:
            policy = EpsilonPolicy(policy, meta.n_actions, args.epsilon, seed=stream.seed(0))
        result = evaluate(policy, env, args.episodes, seed=stream,
                          record_episodes=min(args.record, args.episodes))
    finally:
        env.close()
    summary = {"policy": args.policy, "robot": args.robot, "targets": args.targets, "seed": args.seed,
               "seed_stream": stream.to_dict(),
               "link_scale": scale, "success_threshold_cm": round(env.config.success_threshold_m * 100, 4),
               "epsilon": args.epsilon, "revisit_guard": args.revisit_guard, "oracle_stop": args.oracle_stop,
               "episode_end": _episode_end(args.oracle_stop),
               # eval runs in simulation: its distances are the simulator's truth, used to score the stops
               "distance_source": ("simulator ground truth (episodes end on it)" if args.oracle_stop
                                   else "simulator ground truth (scores the policy's stops; no episode ends on it)"),
               **({"revised_actions": guard.revised_total} if guard else {}), **result.summary()}
    summary["seed_stream"] = stream.to_dict()
    out = Path(args.out)
    if result.videos:
        frames = [f for video in result.videos for f in video]
        summary["video"] = str(write_mp4(frames, out / "eval.mp4", fps=8))
        summary["filmstrip"] = str(write_filmstrip(result.videos[0], out / "filmstrip.png"))
    if args.json:
        print(json.dumps(summary))
    else:
        policy_kind = ("greedy" if args.epsilon == 0 else f"epsilon {args.epsilon:g}") + (
            f", revisit guard ({guard.revised_total} actions revised)" if guard else "")
        stops = summary["stops"]
        print(f"{args.episodes} episodes, {args.robot}, {args.targets} targets, seed stream {stream.describe()}, "
              f"{policy_kind}:")
        print(f"  episodes end {summary['episode_end']}")
        print(f"  success rate {summary['success_rate']:.1%} (distance at the end < "
              f"{summary['success_threshold_cm']:g} cm, the simulator's true distance)")
        print(f"  ended by: the policy's stop {stops['policy']}, the oracle {stops['oracle']}, the step limit "
              f"{stops['step_limit']}, a fault {stops['fault']}; mean steps to the policy's stop "
              f"{summary['steps_to_stop_mean']}")
        print(f"  first passage (within {summary['success_threshold_cm']:g} cm at any step, what an oracle stop "
              f"would count): {summary['first_passage_rate']:.1%}")
        print(f"  final distance: mean {summary['final_distance_cm_mean']:.2f} cm, median "
              f"{summary['final_distance_cm_median']:.2f} cm, p90 {summary['final_distance_cm_p90']:.2f} cm")
        if "video" in summary:
            print(f"  video {summary['video']}, filmstrip {summary['filmstrip']}")
    return 0


def _episode_end(oracle_stop: bool) -> str:
    return ("when the simulator's true distance falls below the threshold (--oracle-stop), or at the policy's "
            "stop, or at the step limit" if oracle_stop else "at the policy's own stop, or at the step limit")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `eval`."""
    parser = subparsers.add_parser("eval", help="evaluate a policy: success rate, final distance, video")
    parser.add_argument("--policy", default="pretrained", help="checkpoint file, run folder, or 'pretrained'")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default puma560)")
    parser.add_argument("--targets", default="random",
                        help="target mode: fixed, random (default), lattice, or region: the held-out wedge a run "
                             "trained with --targets random-outside-region never saw")
    parser.add_argument("--episodes", type=positive_int, default=50, help="episodes (default 50)")
    parser.add_argument("--seed", type=nonneg_int, default=None,
                        help="seed of the first episode, then +1 each (default: the CLI's own seed stream, which "
                             "no training run draws from; a warning when seeds may be the policy's training "
                             "episodes)")
    parser.add_argument("--oracle-stop", action="store_true",
                        help="end each episode, as a success, when the simulator's true distance falls below the "
                             "threshold (the paper's protocol; needed for policy files without a stop action; a "
                             "real arm has no such signal)")
    parser.add_argument("--link-scale", type=positive_float, default=None, help="link scale of the evaluated arm")
    parser.add_argument("--epsilon", type=unit_float, default=0.0,
                        help="random-action probability per step (default 0: greedy; 0.05: DQN's eval protocol)")
    parser.add_argument("--revisit-guard", action=argparse.BooleanOptionalAction, default=True,
                        help="back in a state it has left before, take the best action not yet tried there "
                             "instead of looping (default on; --no-revisit-guard: the plain greedy policy, as "
                             "training evaluates it)")
    parser.add_argument("--record", type=nonneg_int, default=3, help="episodes recorded to the MP4 (default 3)")
    parser.add_argument("--out", default="eval_out", help="folder for eval.mp4 and filmstrip.png")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
