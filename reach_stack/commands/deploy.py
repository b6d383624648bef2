"""`reach-stack deploy`: run a trained policy through the HAL on the sim or a CAN arm (real or mock)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reach_stack.cli_args import finite_float, nonneg_int, positive_float, positive_int


def run(args: argparse.Namespace) -> int:
    """Deploy, print the reach result per episode and overall; write an MP4 and a CAN log."""
    import numpy as np

    from hal.open_arm import ArmSpec
    from reach_stack.deploy import DeployRun, check_deploy_target, deploy, link_scale_note
    from reach_stack.errors import ReachError
    from reach_stack.evaluate import stop_counts
    from reach_stack.media import write_mp4
    from reach_stack.policy_files import load_policy, policy_env_config, training_seed_overlap
    from robots.user_robot import resolve_robot

    if args.mock and args.backend != "can":
        raise ReachError(f"--mock simulates the motors of a CAN arm (--backend can --mock); --backend {args.backend} "
                         "does not use it: drop --mock, or pass --backend can")
    model = resolve_robot(args.robot)  # a catalogue name or a user robot config
    checkpoint = load_policy(args.policy, model.name)  # refused here if it is for another robot
    out = Path(args.out)
    mode = args.target[0] if len(args.target) == 1 and not _is_number(args.target[0]) else None
    target = None if mode else _target(args.target)
    # a bad target mode, or a target out of reach, is refused before the backend connects: nothing moves
    policy_env_config(checkpoint.metadata, mode or "fixed", oracle_stop=args.oracle_stop).validate()
    if args.backend == "can" and not args.mock and args.link_scale != 1.0:
        raise ReachError("--link-scale sets the links of a simulated arm (--backend sim, or --mock); a real arm has "
                         "its own: drop it (calibrate them with `reach-stack calibrate kinematics`)")
    spec = ArmSpec(backend=args.backend, mock=args.mock, interface=args.interface, channel=args.channel,
                   bitrate=args.bitrate, joint_map=args.joint_map, link_scale=args.link_scale, camera=args.camera,
                   feedback_timeout_s=args.feedback_timeout, protocol=args.protocol, fd=args.fd,
                   data_bitrate=args.data_bitrate, control_process=args.control_process,
                   realtime_priority=args.rt_priority, camera_shift_m=tuple(args.camera_shift),
                   camera_turn_deg=tuple(args.camera_turn))
    notes = [check_deploy_target(model, spec, checkpoint.metadata, target) if target is not None else None,
             link_scale_note(checkpoint.metadata, spec.link_scale)]
    for note in filter(None, notes):
        print(f"note: {note}", file=sys.stderr)
    if args.revisit_guard and args.fallback == "ik":
        raise ReachError("--revisit-guard does not apply with --fallback ik (its supervisor drives greedily and "
                         "hands over when progress stops): drop one of them")
    run_plan = DeployRun(episodes=args.episodes, seed=args.seed, target_m=target, targets=mode or "fixed",
                         revisit_guard=args.fallback != "ik" if args.revisit_guard is None else args.revisit_guard,
                         fallback=args.fallback, record=args.record, cut_camera_after=args.cut_camera_after,
                         oracle_stop=args.oracle_stop, hold_after_stop_s=_hold_s(args), score_truth=args.score_truth,
                         can_log=out / "can_log.asc" if args.backend == "can" else None,
                         camera_target=_camera_target(args))

    overlap = training_seed_overlap(checkpoint.metadata, run_plan.stream.seeds(args.episodes))
    if overlap:
        print(f"warning: {overlap}", file=sys.stderr)

    def print_episode(ep: int, report) -> None:
        if not args.json:
            print(f"\repisode {ep}: {'REACHED' if report.success else 'missed '} final distance "
                  f"{report.final_distance_m * 100:.2f} cm in {report.steps} steps ({report.ended_by})")

    result = deploy(model, checkpoint, spec, run_plan, status=None if args.json else _status_line,
                    episode_done=print_episode)
    distances = np.array([r.final_distance_m for r in result.episodes])
    frames = result.frames
    summary = {
        "backend": args.backend + ("+mock" if args.backend == "can" and args.mock else ""),
        "robot": args.robot, "link_scale": args.link_scale, "camera_shift_m": list(spec.camera_shift_m),
        "camera_turn_deg": list(spec.camera_turn_deg), "episodes": len(result.episodes),
        "success_rate": result.success_rate,
        "stops": stop_counts(e.ended_by for e in result.episodes),
        "first_passage_rate": float(np.mean([e.first_passage for e in result.episodes])) if result.episodes else None,
        "final_distance_cm_mean": float(distances.mean() * 100) if result.episodes else None,
        "final_distance_cm_median": float(np.median(distances) * 100) if result.episodes else None,
        "final_distance_cm_p90": float(np.percentile(distances, 90) * 100) if result.episodes else None,
        "steps_to_stop_mean": _mean([e.steps for e in result.episodes if e.ended_by == "stop"]),
        "seconds_to_stop_mean": _mean([e.seconds for e in result.episodes if e.ended_by == "stop"]),
        "hold_drift_mm_max": round(1000 * max(result.hold_drifts_m), 4) if result.hold_drifts_m else None,
        "seed_stream": run_plan.stream.to_dict(),
        "oracle_stop": args.oracle_stop,
        "distance_source": "simulator ground truth" if result.ground_truth else "nominal-model FK estimate",
        "faulted": result.faulted,
        "revisit_guard": run_plan.revisit_guard,
        "revised_actions": result.revised_actions,
        "video": str(write_mp4(frames, out / "deploy.mp4", fps=10)) if frames else None,
        "can_log": str(result.can_log) if result.can_log else None,
        "switches": result.switches,
        "target_source": "camera" if result.camera_target is not None else "given" if target is not None else mode,
    }
    if result.camera_target is not None:
        from reach_stack.camera_target import target_summary

        summary["target"] = target_summary(result.camera_target)
    if result.truth_scores:
        summary.update(_scored_by_truth(result, summary))
    if args.json:
        print(json.dumps(summary))
    else:
        ending = "the oracle's distance or the policy's stop" if args.oracle_stop else "the policy's own stop"
        print(f"{summary['backend']}: success {summary['success_rate']:.0%} over {len(result.episodes)} episodes "
              f"(ended at {ending}: {summary['stops']}), mean final distance "
              f"{_cm(summary['final_distance_cm_mean'])} ({summary['distance_source']}); policy: {result.driver}; "
              f"seeds {run_plan.stream.describe()}")
        if summary["hold_drift_mm_max"] is not None:
            print(f"  after each stop the arm held {_hold_s(args):g} s: largest drift "
                  f"{summary['hold_drift_mm_max']:.3f} mm")
        for event in summary["switches"]:
            print(f"  switch at tick {event['tick']} to {event['to']}: {event['reason']}")
        if "target" in summary:
            _print_target(summary["target"])
        print(f"  video {summary['video']}" + (f", CAN log {summary['can_log']}" if summary["can_log"] else ""))
    return 1 if summary["faulted"] else 0


def _scored_by_truth(result, summary: dict) -> dict:
    """The summary's success and distances by a stand-in's truth (--score-truth); what the run itself measured
    (the nominal-model FK estimate) moves under "estimated"."""
    import numpy as np

    distances = np.array([s.final_distance_m for s in result.truth_scores if s.final_distance_m is not None])
    keys = ("success_rate", "final_distance_cm_mean", "final_distance_cm_median", "final_distance_cm_p90")
    scored = {
        "success_rate": float(np.mean([s.success for s in result.truth_scores])),
        "final_distance_cm_mean": float(distances.mean() * 100) if distances.size else None,
        "final_distance_cm_median": float(np.median(distances) * 100) if distances.size else None,
        "final_distance_cm_p90": float(np.percentile(distances, 90) * 100) if distances.size else None,
    }
    return {**scored, "estimated": {key: summary[key] for key in keys},
            "distance_source": "stand-in simulator truth (--score-truth: for scoring only, the episodes ran on the "
                               "nominal-model FK estimate; a real arm has none)"}


def _cm(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f} cm"


def _camera_target(args: argparse.Namespace):
    """The camera-target spec of --calibration (None without it). Raises ReachError for --camera-name where it
    does not apply."""
    from reach_stack.errors import ReachError

    if args.camera_name is not None and (args.calibration is None or args.backend != "can" or args.mock):
        raise ReachError("--camera-name is the identity a real arm's calibration files give its --camera (with "
                         "--calibration, --backend can without --mock); a simulated camera names itself: drop it")
    if args.calibration is None:
        return None
    from reach_stack.camera_target import CameraTargetSpec

    return CameraTargetSpec(Path(args.calibration), args.camera_name or args.camera, args.max_reprojection_px)


def _print_target(target: dict) -> None:
    check = target["calibration_check"]
    checked = (f"tool marker {check['reprojection_px']:.1f} px from its projection (max {check['max_px']:g})"
               if check["reprojection_px"] is not None else check["note"])
    line = f"  target from the camera ({target['calibration']}: {checked}); lost in {target['lost_episodes']} episodes"
    if target["error_cm_median"] is not None:
        line += (f"; localisation error against {target['error_against']}: median {target['error_cm_median']:.2f} "
                 f"cm, p90 {target['error_cm_p90']:.2f} cm")
    print(line)
    for i, episode in enumerate(target["episodes"]):
        if episode["lost_reason"] is not None:
            print(f"  episode {i}: the arm held {episode['lost_ticks']} of {episode['ticks']} ticks: "
                  f"{episode['lost_reason']}")


def _hold_s(args: argparse.Namespace) -> float:
    if args.hold_after_stop is not None:
        return args.hold_after_stop
    return 1.0 if args.backend == "can" else 0.0


def _mean(values: list[float]) -> float | None:
    return round(float(sum(values) / len(values)), 4) if values else None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _target(values: list[str]):
    import numpy as np

    from reach_stack.errors import ReachError

    if len(values) != 3:
        raise ReachError(f"--target takes X Y Z in metres or a mode (random, fixed, lattice), got {' '.join(values)}")
    try:
        return np.array([finite_float(v) for v in values])
    except argparse.ArgumentTypeError as exc:
        raise ReachError(f"--target: {exc}") from None


def _status_line(episode: int):
    def show(text: str) -> None:
        sys.stdout.write(f"\repisode {episode}: {text}")
        sys.stdout.flush()

    return show


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `deploy`."""
    parser = subparsers.add_parser(
        "deploy", help="run a trained policy through the HAL (sim, or CAN: real arm or --mock)",
        description="Deploy a policy: the same observations and the same hal.Arm front as in training. "
                    "With --backend can --mock, simulated motors answer on a virtual CAN bus.")
    parser.add_argument("--policy", default="pretrained", help="checkpoint file, run folder, or 'pretrained'")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default puma560)")
    parser.add_argument("--backend", default="sim", help="sim or can (default sim)")
    parser.add_argument("--mock", action="store_true", help="CAN: simulated motors on a virtual bus")
    parser.add_argument("--protocol", default="mit",
                        help="CAN: mit (MIT actuator frames, default) or cia402 (CiA 402 drives over CANopen)")
    parser.add_argument("--interface", default=None, help="python-can interface (virtual, socketcan, ...)")
    parser.add_argument("--channel", default=None, help="python-can channel (e.g. can0)")
    parser.add_argument("--bitrate", type=int, default=None, help="CAN bitrate [bit/s] (nominal rate with --fd)")
    parser.add_argument("--fd", action="store_true", help="CAN: open the bus as CAN FD, FD frames (MIT protocol)")
    parser.add_argument("--data-bitrate", type=int, default=None, metavar="BIT_S",
                        help="CAN FD data-phase bitrate [bit/s], with --fd (e.g. 5000000)")
    parser.add_argument("--joint-map", default=None, help="CAN calibration file (motor ids, directions, ...)")
    parser.add_argument("--control-process", action="store_true",
                        help="real CAN arm: run its control loop (limits, monitor, ruckig, bus threads) in a process "
                             "of its own, so that inference and the camera here cannot delay a period (docs/can.md)")
    parser.add_argument("--rt-priority", type=int, default=None, metavar="P",
                        help="CAN: SCHED_FIFO priority 1..99 for the control loop (the whole control process with "
                             "--control-process); where the OS refuses, it runs normally and says so")
    parser.add_argument("--feedback-timeout", type=positive_float, default=None, metavar="S",
                        help="CAN feedback watchdog [s], for CiA 402 also the heartbeat consumer time (default 0.1 on "
                             "hardware, 0.5 with --mock; give 0.5 for a mock-arm stand-in in another process)")
    parser.add_argument("--camera", default=None,
                        help="real arm: OpenCV camera index, file or URL (e.g. a stand-in's "
                             "http://127.0.0.1:PORT/stream.mjpg)")
    parser.add_argument("--score-truth", default=None, metavar="URL",
                        help="score the episodes by a stand-in arm's simulator truth (mock-arm --serve-truth "
                             "prints its URL), read after each episode, never during one; a real arm has none. "
                             "Needs --target X Y Z, the stand-in's, or --calibration DIR (the camera finds it; the "
                             "JSON's target error is then against the stand-in's)")
    parser.add_argument("--calibration", default=None, metavar="DIR",
                        help="the target from the camera: DIR holds intrinsics.json and extrinsics.json (reach-stack "
                             "calibrate camera|extrinsics, for this robot and camera; kinematics.json is used when "
                             "there); the arm holds while the target is lost (docs/camera-target.md)")
    parser.add_argument("--camera-name", default=None, metavar="NAME",
                        help="with --calibration on a real arm: the camera's identity in the calibration files "
                             "(default: the --camera source as given); a mock-arm stand-in's camera is the "
                             "simulated one, sim:ROBOT (reach-stack calibrate camera|extrinsics --sim)")
    parser.add_argument("--max-reprojection-px", type=positive_float, default=12.0, metavar="PX",
                        help="with --calibration: refuse to move when the tool marker lies farther than PX from "
                             "where the calibration projects it (a camera that moved; default 12, at 640x480)")
    parser.add_argument("--link-scale", type=positive_float, default=1.0,
                        help="the simulated/mock arm's link-length factor (the model stays nominal)")
    parser.add_argument("--camera-shift", type=float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("DX", "DY", "DZ"),
                        help="the simulated/mock plant's camera moved this far [m] along the world axes from where "
                             "the setup (and its calibration) puts it, e.g. 0.02 0 -0.01; at most 0.25")
    parser.add_argument("--camera-turn", type=float, nargs=2, default=[0.0, 0.0], metavar=("YAW", "PITCH"),
                        help="the simulated/mock plant's camera turned by YAW and PITCH [deg] from the setup's; at "
                             "most 15")
    parser.add_argument("--target", nargs="+", default=["random"],
                        help="X Y Z in metres, or a target mode: random (default), fixed, lattice")
    parser.add_argument("--fallback", choices=["ik", "none"], default="none",
                        help="ik: a supervisor hands over to the Pinocchio IK controller when the policy misbehaves "
                             "(camera lost, non-finite Q-values, no progress)")
    parser.add_argument("--cut-camera-after", type=positive_int, default=None, metavar="N",
                        help="fault injection: the camera fails after N frames")
    parser.add_argument("--revisit-guard", action=argparse.BooleanOptionalAction, default=None,
                        help="back in a state it has left before, the policy takes the best action not yet "
                             "tried there instead of looping (default on, off with --fallback ik, whose "
                             "supervisor drives greedily and hands over when progress stops)")
    parser.add_argument("--episodes", type=positive_int, default=3, help="episodes (default 3)")
    parser.add_argument("--seed", type=nonneg_int, default=None,
                        help="seed of the first episode, then +1 each (default: the CLI's own seed stream, which no "
                             "training run draws from)")
    parser.add_argument("--oracle-stop", action="store_true",
                        help="also end each episode, as a success, when the world's distance falls below the "
                             "threshold: the simulator's truth (sim, mock), the nominal model's FK on a real arm. "
                             "Needed for policy files without a stop action")
    parser.add_argument("--hold-after-stop", type=positive_float, default=None, metavar="S",
                        help="after the policy's stop, hold the arm S seconds and report the end effector's drift "
                             "(default 1 on CAN, 0 on sim)")
    parser.add_argument("--record", type=nonneg_int, default=1, help="episodes recorded to the MP4 (default 1)")
    parser.add_argument("--out", default="deploy_out", help="folder for deploy.mp4 and can_log.asc")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
