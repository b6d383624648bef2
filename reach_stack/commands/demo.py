"""`reach-stack demo`: the main job on embedded defaults — train in sim, evaluate, deploy to a mock CAN arm.

The demo's small fixed-target policy runs the paper's protocol: its episodes end, as successes, when the
simulator's true distance (on the mock arm: its plant's) falls below 2 cm, and it has no stop action of its
own. It says so when it prints the result. `reach-stack train` trains a policy that declares its own stop.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from reach_stack.cli_args import nonneg_int, positive_int


def run(args: argparse.Namespace) -> int:
    """Train a small policy (fixed target), evaluate it with a video, deploy it over CAN to the mock arm."""
    import numpy as np

    from hal.open_arm import ArmSpec
    from policies.checkpoint import load_checkpoint
    from reach_stack.deploy import DeployRun, deploy
    from reach_stack.evaluate import evaluate
    from reach_stack.media import write_filmstrip, write_mp4
    from reach_stack.policy_files import checkpoint_policy, revisit_guarded
    from reach_stack.seeds import Purpose, SeedStream
    from reach_stack.train import TrainConfig, Trainer
    from robots.user_robot import resolve_robot, robot_spec

    out = Path(args.out)
    run_dir = out / "run"
    config = TrainConfig(robot=robot_spec(args.robot), targets="fixed", steps=args.steps, seed=args.seed,
                         eval_every_steps=1000, eval_episodes=2, checkpoint_every_steps=2000,
                         stop_at_success=1.0, terminate_on_success=True, heldout_episodes=2)
    print(f"1/3 training a DQN from pixels: {args.robot}, fixed target, up to {args.steps} steps "
          f"(stops at 100 % evaluation success) -> {run_dir}")
    trainer = Trainer(config, run_dir, resume=args.resume and (run_dir / "config.json").exists(),
                      progress=not args.no_progress)
    try:
        result = trainer.run_training()
        print("2/3 evaluating the trained policy in simulation (video + filmstrip)")
        checkpoint = load_checkpoint(run_dir / "checkpoints" / "best.pt", expect={"robot": trainer.description.name})
        policy = revisit_guarded(checkpoint_policy(checkpoint), trainer.eval_env)  # as eval and deploy run it
        ev = evaluate(policy, trainer.eval_env, episodes=3, seed=SeedStream(Purpose.CLI, args.seed),
                      record_episodes=1)
    finally:
        trainer.close()
    video = write_mp4(ev.videos[0], out / "eval.mp4", fps=8)
    strip = write_filmstrip(ev.videos[0], out / "filmstrip.png")
    print(f"    sim: success {ev.success_rate:.0%}, final distance {np.mean(ev.final_distances_m) * 100:.2f} cm")
    print("3/3 deploying through the CAN backend to the mock arm (virtual bus, MIT-protocol motors)")
    model = resolve_robot(config.robot)
    deployed = deploy(model, checkpoint, ArmSpec(backend="can", mock=True),
                      DeployRun(episodes=1, targets="fixed", record=0, can_log=out / "can_log.asc",
                                oracle_stop=True))
    report = deployed.episodes[0]
    summary = {"run_dir": str(run_dir), "train_steps": result.env_steps, "train_wall_s": round(result.wall_s, 1),
               "sim_success_rate": ev.success_rate, "can_reached": report.success,
               "can_final_distance_cm": round(report.final_distance_m * 100, 3), "can_steps": report.steps,
               "can_frames_sent": deployed.can_frames_sent, "episode_end": ORACLE_NOTE,
               "reward_curve": str(run_dir / "reward_curve.png"),
               "video": str(video), "filmstrip": str(strip), "can_log": str(out / "can_log.asc")}
    if args.json:
        print(json.dumps(summary))
    else:
        verdict = "REACHED" if report.success else "MISSED"
        print(f"    CAN mock arm: {verdict} the target, final distance {summary['can_final_distance_cm']:.2f} cm "
              f"after {report.steps} steps ({deployed.can_frames_sent} command frames sent; {deployed.driver})")
        print(f"    ({ORACLE_NOTE})")
        print(f"outputs: reward curve {summary['reward_curve']}, video {video}, filmstrip {strip}, "
              f"CAN log {summary['can_log']}")
    return 0 if report.success else 1


ORACLE_NOTE = ("episodes ended on the simulator oracle: the mock plant's true distance below 2 cm; a real arm has "
               "no such signal, and `reach-stack train` trains a policy that declares its own stop")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `demo`."""
    parser = subparsers.add_parser("demo", help="the main job: train in sim, evaluate, deploy to a mock CAN arm",
                                   description=__doc__)
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default puma560)")
    parser.add_argument("--steps", type=positive_int, default=15_000, help="training step budget (default 15000)")
    parser.add_argument("--seed", type=nonneg_int, default=0)
    parser.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted demo run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print one JSON object at the end")
    parser.set_defaults(func=run)
