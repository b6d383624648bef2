"""`reach-stack train`: learn to reach from pixels in simulation; writes a run folder."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reach_stack.cli_args import (
    add_update_variant_options,
    fraction,
    magnification,
    nonneg_int,
    parse_agent_overrides,
    positive_float,
    positive_int,
    runtime_config,
)
from reach_stack.scene_objects import DEFAULT_RIG, RIGS


def run(args: argparse.Namespace) -> int:
    """Train (or resume) one run and print where its outputs are."""
    from reach_stack.train import TrainConfig, Trainer, stored_steps
    from robots.user_robot import resolve_robot, robot_spec

    robot = robot_spec(args.robot)  # a user arm's config is recorded by its absolute path
    out = Path(args.out or f"runs/{resolve_robot(robot).name}-{args.targets}-{args.arch}-{args.preset}-s{args.seed}")
    steps = args.steps
    if steps is None:  # a resumed run keeps its own total; a new one gets the default
        steps = (stored_steps(out) if args.resume else None) or TrainConfig.steps
    config = TrainConfig(robot=robot, arch=args.arch, preset=args.preset, targets=args.targets,
                         action_set=args.action_set, reward=args.reward, steps=steps, seed=args.seed,
                         link_scale=args.link_scale, eval_every_steps=args.eval_every,
                         eval_episodes=args.eval_episodes, checkpoint_every_steps=args.checkpoint_every,
                         stop_at_success=args.stop_at_success, goal_policy=args.goal_policy,
                         success_bonus=args.success_bonus, terminate_on_success=args.oracle_stop,
                         stop_bonus=args.stop_bonus, false_stop_penalty=args.false_stop_penalty,
                         heldout_episodes=args.heldout_episodes, rig=args.rig, randomise=args.randomise,
                         success_threshold_m=args.success_threshold_cm / 100, joint_input=args.joint_input,
                         zoom=args.zoom, init_from=args.init_from,
                         success_threshold_final_m=None if args.threshold_curriculum_cm is None
                         else args.threshold_curriculum_cm / 100)
    _validate_names(config)
    overrides = parse_agent_overrides(args.set)
    trainer = Trainer(config, out, resume=args.resume, progress=not args.no_progress, agent_overrides=overrides,
                      runtime=runtime_config(args))
    print(trainer.agent.tuning.describe(), file=sys.stderr if args.json else sys.stdout, flush=True)
    try:
        result = trainer.run_training()
    finally:
        trainer.close()
    summary = {"run_dir": str(result.run_dir), "env_steps": result.env_steps, "wall_s": round(result.wall_s, 1),
               "train_wall_s": round(result.train_wall_s, 1), "best_eval_success": result.best_success,
               "reached_goal_at_step": result.reached_goal_at_step, "last_eval": result.last_eval,
               "heldout": result.heldout, "interrupted": result.interrupted}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"run folder: {result.run_dir}  ({result.env_steps} steps, {result.wall_s:.0f} s)")
        print(f"  reward curve: {result.run_dir / 'reward_curve.png'}")
        print(f"  checkpoints:  {result.run_dir / 'checkpoints'} (latest.pt, best.pt)")
        if result.last_eval:
            e = result.last_eval
            print(f"  last training-time evaluation: success {e['success_rate']:.0%}, final distance mean "
                  f"{e['final_distance_cm_mean']:.2f} cm, median {e['final_distance_cm_median']:.2f} cm")
        if result.heldout:
            for name in ("greedy", "guarded"):
                h = result.heldout[name]
                print(f"  held-out ({h['seed_stream']}, {h['episodes']} episodes), {name}: success "
                      f"{h['success_rate']:.0%} at {_ending(config)}, first passage {h['first_passage_rate']:.0%}, "
                      f"final distance median {h['final_distance_cm_median']:.2f} cm")
        if result.interrupted:
            print(f"  interrupted: continue with `reach-stack train --out {result.run_dir} --resume`")
    return 130 if result.interrupted else 0


def _ending(config) -> str:
    return "the oracle's stop (simulator truth)" if config.terminate_on_success else "the policy's stop"


def _validate_names(config) -> None:
    """Fail before any work when a name is unknown (each error lists the valid names)."""
    from policies.networks import list_networks
    from policies.presets import get_preset
    from reach_stack.env import ReachConfig
    from reach_stack.errors import unknown
    from reach_stack.train import robot_description

    robot_description(config)
    get_preset(config.preset)
    if config.arch not in list_networks():
        raise unknown("network", config.arch, list_networks())
    ReachConfig(action_set=config.resolved_action_set, reward=config.reward, targets=config.targets).validate()


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `train`."""
    parser = subparsers.add_parser(
        "train", help="train a pixel DQN in simulation (run folder with checkpoints, metrics, plots)",
        description="Train a DQN to reach targets from camera pixels in pybullet. Ctrl-C saves the run; "
                    "`--resume` continues it (also after a crash: from the last checkpoint).")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name (reach-stack robots list) or a user robot config .toml/.json "
                             "(default puma560)")
    parser.add_argument("--arch", default="drl1", help="network: drl1 (smaller) or drl2 (larger), the paper's")
    parser.add_argument("--preset", default="fast",
                        help="agent hyper-parameters: a preset version (fast-v1, fast-v2, paper-v1, robust-v1) or an "
                             "alias of the newest: fast (default), paper or robust (fast-v2's agent, trained under the "
                             "robust-v1 domain randomisation); the run records the version")
    parser.add_argument("--randomise", default=None, metavar="NAME",
                        help="domain randomisation of every training episode: none, or robust-v1 (links x0.90-x1.25 "
                             "each, camera within 3 cm / 3 deg, light, colours, target size, joint-reading offset "
                             "and noise; see docs/tuning.md). Default: the preset's (robust: robust-v1, else none). "
                             "eval and deploy never randomise")
    parser.add_argument("--targets", default="random",
                        help="target mode: fixed, random, lattice, or random-outside-region (random targets "
                             "except a held-out wedge of the workspace; evaluate on it with eval --targets region)")
    parser.add_argument("--action-set", default="auto",
                        help="paper, fine, with +noop and/or +stop (e.g. fine+stop); auto = fine for random targets, "
                             "else paper, with the stop action (none with --oracle-stop)")
    parser.add_argument("--oracle-stop", action="store_true",
                        help="end each episode, as a success, when the simulator's true distance falls below the "
                             "threshold (the paper's protocol; a real arm has no such signal). Default: the policy "
                             "declares arrival with its stop action")
    parser.add_argument("--rig", default=DEFAULT_RIG, choices=sorted(RIGS),
                        help=f"how the target, what holds it and the tool marker look (default {DEFAULT_RIG}: a "
                             "shadow disc no real setup has, the marker vanishes inside the target within 3 cm; "
                             "stand-v1: the ball on a post, a marker visible down to 1 cm, buildable; docs/rig.md)")
    parser.add_argument("--stop-bonus", type=float, default=2.0,
                        help="reward of a stop within the threshold (default 2)")
    parser.add_argument("--false-stop-penalty", type=float, default=1.0,
                        help="cost of a stop outside the threshold (default 1)")
    parser.add_argument("--heldout-episodes", type=nonneg_int, default=100,
                        help="episodes of the final held-out evaluation after training, on seeds nothing during "
                             "training saw (default 100; 0: none)")
    parser.add_argument("--reward", default="distance",
                        help="distance (default), paper (the sign reward) or log-distance (scale-free, for "
                             "precise finishes)")
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="env steps in total (default 30000; with --resume: the run's own total, or a new "
                             "total, not below the steps done)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="the one seed of the run (default 0)")
    parser.add_argument("--link-scale", type=positive_float, default=1.0, help="scale all link lengths (default 1.0)")
    parser.add_argument("--eval-every", type=positive_int, default=2500, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=positive_int, default=20, help="episodes per evaluation")
    parser.add_argument("--checkpoint-every", type=positive_int, default=2500, help="env steps between saves")
    parser.add_argument("--stop-at-success", type=fraction, default=None,
                        help="stop once greedy evaluation success reaches this fraction (e.g. 1.0)")
    parser.add_argument("--goal-policy", choices=["greedy", "guarded"], default="greedy",
                        help="--stop-at-success judges the plain greedy policy (default) or the same behind the "
                             "revisit guard, as eval and deploy run it (eval.csv has both)")
    parser.add_argument("--success-bonus", type=float, default=0.0, help="reward added on success (default 0)")
    parser.add_argument("--success-threshold-cm", type=positive_float, default=2.0,
                        help="an episode succeeds when the policy stops within this distance [cm] (default 2)")
    parser.add_argument("--threshold-curriculum-cm", type=positive_float, default=None, metavar="CM",
                        help="tighten the success threshold by x0.8 after each epoch with >= 80%% training "
                             "success, down to CM (e.g. 0.5 for sub-centimetre finishes with the fine set)")
    parser.add_argument("--joint-input", action="store_true",
                        help="the policy also reads the arm's joint angles beside the pixels (fed into the "
                             "hidden fc layer; not in the paper). eval and deploy read it from the policy file")
    parser.add_argument("--zoom", type=magnification, default=None, metavar="X",
                        help="a second view beside each frame: the camera's window around the target ball (found "
                             "by its colour in the camera's frame), magnified X times, e.g. 4, so the last "
                             "centimetres show (docs/tuning.md). eval and deploy read it from the policy file")
    parser.add_argument("--init-from", default=None, metavar="POLICY",
                        help="start from this policy's weights (pretrained, a policy file or a run folder) instead "
                             "of a random network: a fine-tune, e.g. of the shipped policy under --randomise. The "
                             "policy must fit the run (robot, action set, network, observation); exploration starts "
                             "at 0.2 unless --set epsilon_start=... The checkpoints record it")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override an agent hyper-parameter of the preset, e.g. --set train_freq=8 (repeatable)")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch threads (default: chosen for this CPU by a timed trial, cached)")
    add_update_variant_options(parser)
    parser.add_argument("--out", default=None,
                        help="run folder (default runs/ROBOT-TARGETS-ARCH-PRESET-sSEED, ROBOT the robot's name)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.set_defaults(func=run)
