"""`reach-stack mock-arm`: simulated CAN motors of a robot, answering on a python-can bus.

On a bus another process reaches (udp_multicast, socketcan) and with `--camera-port`, it is a stand-in for a
real arm: the plant's camera is served as an MJPEG stream, the target drawn where `--target` places it, and
`reach-stack deploy` drives it as it drives a real arm (docs/can.md, "A stand-in arm in another process").
"""

from __future__ import annotations

import argparse
import contextlib
import time
from typing import TYPE_CHECKING

from reach_stack.cli_args import finite_float, image_size, nonneg_int, positive_float, rt_priority
from reach_stack.scene_objects import DEFAULT_RIG, RIGS

if TYPE_CHECKING:
    from collections.abc import Iterator

    import numpy as np

    from hal.camera_stream import MjpegServer
    from hal.can.mock_base import PlantMock
    from hal.sim.scene import SimScene


def run(args: argparse.Namespace) -> int:
    """Run the mock motors until Ctrl-C or --duration; optionally write the joint map a CanArm needs and serve
    the plant's camera (and its truth)."""
    import numpy as np

    from hal.can.joint_map import JointMap
    from hal.can.mock import MockArm
    from hal.open_arm import check_fd_settings, plant_description
    from hal.sim.scene import SimScene
    from reach_stack.errors import ReachError
    from robots.user_robot import resolve_robot

    model = resolve_robot(args.robot)
    if args.protocol == "cia402":
        from hal.can.cia402.joint_map import Cia402JointMap
        from hal.can.cia402.mock import MockCia402Arm

        maps, make, ids_of, label = Cia402JointMap, MockCia402Arm, (lambda m: m.node_ids), "CiA 402 node ids"
    elif args.protocol == "mit":
        maps, make, ids_of, label = JointMap, MockArm, (lambda m: m.motor_ids), "motor ids"
    else:
        raise ReachError(f"unknown --protocol {args.protocol!r}; choose mit or cia402")
    check_fd_settings("can", args.protocol, args.fd, None, args.data_bitrate, None)  # ArmSpecError: what to drop
    if args.serve_truth and args.camera_port is None:
        raise ReachError("--serve-truth serves the truth beside the camera stream: add --camera-port PORT")
    if args.target is not None and args.camera_port is None:
        raise ReachError("--target draws the target in the served camera's scene: add --camera-port PORT")
    fd = {"fd": True, "data_bitrate": args.data_bitrate} if args.fd else {}
    joint_map = maps.load(args.joint_map) if args.joint_map else maps.default_for(model)
    if args.write_joint_map:
        print(f"wrote the joint map (calibration file) to {joint_map.save(args.write_joint_map)}")
    plant = SimScene(plant_description(model, args.link_scale))  # the nominal arm's camera
    channel = _channel(args.interface, args.channel)
    mock = make(model, joint_map, plant=plant, interface=args.interface, channel=channel, **fd)
    if args.interface == "virtual":
        print("note: python-can's virtual bus is in-process only; another process cannot reach these motors. "
              "`reach-stack deploy --backend can --mock` runs motors and controller in one process; "
              "use --interface udp_multicast (or socketcan) for a separate process.")
    ids = ", ".join(f"0x{m:02x}" for m in ids_of(joint_map))
    print(f"mock {model.name} (links x{args.link_scale:g}) on {args.interface}:{mock.channel}"
          f"{' (CAN FD)' if args.fd else ''}, {label} {ids}")
    target = None if args.target is None else np.array(args.target)
    end = time.monotonic() + args.duration if args.duration else None
    with _motors_realtime(args.rt_priority):  # the motors' threads start inside and keep it; the camera does not
        mock.start()
    with mock, _served_camera(args, mock, plant, target) as server:
        if server is not None:
            _print_deploy_hint(args, mock.channel, server, target, model.name)
        print("Ctrl-C stops", flush=True)
        try:
            while end is None or time.monotonic() < end:
                time.sleep(0.5)
                q = np.rad2deg(mock.joint_positions())
                print(f"\rjoints [deg] {np.array2string(q, precision=1, suppress_small=True)}", end="", flush=True)
        except KeyboardInterrupt:
            pass
    print("\nmock arm stopped")
    return 0


@contextlib.contextmanager
def _motors_realtime(priority: int | None) -> Iterator[None]:
    """This thread at SCHED_FIFO `priority` for the block (None: unchanged), so that the threads started inside
    inherit it, then back to the scheduling it had. A real arm's drives answer on time whatever its host runs; on
    a busy machine the stand-in's motors keep that only above the other work (docs/can.md). Prints what the OS
    granted (the priority, or why it refused)."""
    if priority is None:
        yield
        return
    import os

    from hal.realtime import request_fifo

    try:
        before = (os.sched_getscheduler(0), os.sched_getparam(0))
    except (AttributeError, OSError):
        before = None
    print(f"mock motors' threads: {request_fifo(priority)}")
    try:
        yield
    finally:
        if before is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, before[0], before[1])


def _channel(interface: str, channel: str | None) -> str | None:
    """The channel to open: udp_multicast's default group and port spelt out, else as given."""
    from hal.can.udp import INTERFACE, parse_channel

    if interface != INTERFACE:
        return channel
    group, port = parse_channel(channel)  # CanConfigError for a group that is not multicast
    return f"[{group}]:{port}" if ":" in group else f"{group}:{port}"


@contextlib.contextmanager
def _served_camera(args: argparse.Namespace, mock: PlantMock, plant: SimScene, target: np.ndarray | None
                   ) -> Iterator[MjpegServer | None]:
    """The MJPEG server of the plant's camera (with /truth where asked) while the block runs, or None without
    --camera-port."""
    if args.camera_port is None:
        yield None
        return
    from hal.camera_stream import MjpegServer
    from reach_stack.scene_objects import rig_looks
    from reach_stack.stand_in import TRUTH_PATH, StandInScene

    with StandInScene(plant, mock.joint_positions, rig_looks(args.rig), target, args.camera_size) as scene:
        routes = {TRUTH_PATH: lambda: scene.truth().to_json()} if args.serve_truth else {}
        with MjpegServer(scene.render, host=args.camera_host, port=args.camera_port, fps=args.camera_fps,
                         json_routes=routes) as server:
            yield server


def _print_deploy_hint(args: argparse.Namespace, channel: str | None, server: MjpegServer,
                       target: np.ndarray | None, robot_name: str) -> None:
    from reach_stack.stand_in import TRUTH_PATH

    print(f"camera stream: {server.url}")
    truth_url = f"http://{server.host}:{server.port}{TRUTH_PATH}"
    if args.serve_truth:
        print(f"simulator truth (for scoring; a real arm has none): {truth_url}")
    joint_map = args.write_joint_map or args.joint_map or "FILE (write it with --write-joint-map FILE)"
    where = f" --target {' '.join(f'{v:g}' for v in target)}" if target is not None else " --target X Y Z"
    truth = f" --score-truth {truth_url}" if args.serve_truth else ""
    command = (f"reach-stack deploy --robot {args.robot} --backend can --protocol {args.protocol} --interface "
               f"{args.interface} --channel {channel} --joint-map {joint_map} --camera {server.url}")
    print(f"deploy to it: {command}{where} --feedback-timeout 0.5{truth} --policy POLICY (a policy that declares "
          "its own stop, as the shipped files do; add --oracle-stop for one without: the model's distance then ends "
          "the episodes; start this stand-in with the policy's --rig)")
    if args.camera_size is not None:
        print(f"or let its camera find the target (calibration files of sim:{robot_name} at "
              f"{args.camera_size[0]}x{args.camera_size[1]}: `reach-stack calibrate camera|extrinsics --sim`, "
              f"docs/camera-target.md): {command} --calibration DIR --camera-name sim:{robot_name} "
              f"--feedback-timeout 0.5{truth} --policy POLICY")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `mock-arm`."""
    parser = subparsers.add_parser("mock-arm", help="simulated CAN motors (and camera plant) of a robot",
                                   description="Simulated motors of a robot on a python-can bus. On a bus another "
                                               "process reaches (udp_multicast, socketcan) and with --camera-port "
                                               "it stands in for a real arm: `reach-stack deploy --backend can "
                                               "--interface ... --joint-map FILE --camera URL` drives it.")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default puma560)")
    parser.add_argument("--link-scale", type=positive_float, default=1.0,
                        help="the simulated arm's link-length factor (the 'real' arm that differs from the model; "
                             "its camera stays where the model's is)")
    parser.add_argument("--protocol", default="mit",
                        help="mit (MIT actuator motors, default) or cia402 (CiA 402 servo drives over CANopen)")
    parser.add_argument("--interface", default="virtual",
                        help="python-can interface: virtual (this process only), udp_multicast (other processes "
                             "on this host), socketcan")
    parser.add_argument("--channel", default=None,
                        help="channel (default: a fresh virtual channel; udp_multicast: GROUP[:PORT], default "
                             "239.74.163.2:43113)")
    parser.add_argument("--fd", action="store_true", help="MIT motors on a CAN FD bus, answering with FD frames")
    parser.add_argument("--data-bitrate", type=int, default=None, metavar="BIT_S",
                        help="CAN FD data-phase bitrate [bit/s], with --fd (where the interface takes one)")
    parser.add_argument("--joint-map", default=None, help="calibration file to use (default: the mock's map)")
    parser.add_argument("--write-joint-map", default=None, help="write the joint map to this JSON file")
    parser.add_argument("--camera-port", type=nonneg_int, default=None, metavar="PORT",
                        help="serve the plant's camera as MJPEG at http://HOST:PORT/stream.mjpg (0: a free port; "
                             "the URL is printed), for deploy --camera URL")
    parser.add_argument("--camera-host", default="127.0.0.1",
                        help="address the camera stream listens on (default 127.0.0.1: this host only)")
    parser.add_argument("--camera-fps", type=positive_float, default=30.0,
                        help="frames per second of the camera stream (default 30)")
    parser.add_argument("--camera-size", type=image_size, default=None, metavar="WxH",
                        help="size of the streamed frames, e.g. 640x480 as a real camera gives them (the same "
                             "camera and vertical field of view; calibrate it at that size for deploy "
                             "--calibration); default: the policy camera's 84x84")
    parser.add_argument("--target", nargs=3, type=finite_float, default=None, metavar=("X", "Y", "Z"),
                        help="draw the target ball here [m] in the served camera's scene (give deploy the same "
                             "--target); needs --camera-port")
    parser.add_argument("--rig", default=DEFAULT_RIG, choices=sorted(RIGS),
                        help="looks of the target and tool marker, those the policy was trained with (default "
                             f"{DEFAULT_RIG}; the shipped policies': stand-v1; docs/rig.md)")
    parser.add_argument("--serve-truth", action="store_true",
                        help="also serve the simulator's truth (tool, target, distance) as JSON at /truth, for "
                             "deploy --score-truth URL (scoring only; a real arm has none)")
    parser.add_argument("--rt-priority", type=rt_priority, default=None, metavar="P",
                        help="SCHED_FIFO priority 1..99 for the mock motors' threads (not its camera), as a real "
                             "arm's drives answer on time on a busy machine; needs CAP_SYS_NICE or root (a refusal "
                             "is printed and the motors run at normal priority)")
    parser.add_argument("--duration", type=positive_float, default=None, help="seconds to run (default: until Ctrl-C)")
    parser.set_defaults(func=run)
