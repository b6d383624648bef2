"""`reach-stack mock-arm`: simulated CAN motors of a robot, answering on a python-can bus."""

from __future__ import annotations

import argparse
import time

from reach_stack.cli_args import positive_float


def run(args: argparse.Namespace) -> int:
    """Run the mock motors until Ctrl-C or --duration; optionally write the joint map a CanArm needs."""
    import numpy as np

    from hal.can.joint_map import JointMap
    from hal.can.mock import MockArm
    from hal.open_arm import check_fd_settings
    from hal.sim.scene import SimScene
    from reach_stack.errors import ReachError
    from robots.description import scaled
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
    fd = {"fd": True, "data_bitrate": args.data_bitrate} if args.fd else {}
    joint_map = maps.load(args.joint_map) if args.joint_map else maps.default_for(model)
    if args.write_joint_map:
        print(f"wrote the joint map (calibration file) to {joint_map.save(args.write_joint_map)}")
    plant = SimScene(model if args.link_scale == 1.0 else scaled(model, args.link_scale))
    mock = make(model, joint_map, plant=plant, interface=args.interface, channel=args.channel, **fd)
    if args.interface == "virtual":
        print("note: python-can's virtual bus is in-process only; another process cannot reach these motors. "
              "`reach-stack deploy --backend can --mock` runs motors and controller in one process; "
              "use --interface socketcan for a separate process.")
    ids = ", ".join(f"0x{m:02x}" for m in ids_of(joint_map))
    print(f"mock {model.name} (links x{args.link_scale:g}) on {args.interface}:{mock.channel}"
          f"{' (CAN FD)' if args.fd else ''}, {label} {ids}; Ctrl-C stops")
    end = time.monotonic() + args.duration if args.duration else None
    with mock:
        try:
            while end is None or time.monotonic() < end:
                time.sleep(0.5)
                q = np.rad2deg(mock.joint_positions())
                print(f"\rjoints [deg] {np.array2string(q, precision=1, suppress_small=True)}", end="", flush=True)
        except KeyboardInterrupt:
            pass
    print("\nmock arm stopped")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `mock-arm`."""
    parser = subparsers.add_parser("mock-arm", help="simulated CAN motors (and camera plant) of a robot")
    parser.add_argument("--robot", default="puma560",
                        help="catalogue robot name or a user robot config .toml/.json (default puma560)")
    parser.add_argument("--link-scale", type=positive_float, default=1.0,
                        help="the simulated arm's link-length factor (the 'real' arm that differs from the model)")
    parser.add_argument("--protocol", default="mit",
                        help="mit (MIT actuator motors, default) or cia402 (CiA 402 servo drives over CANopen)")
    parser.add_argument("--interface", default="virtual", help="python-can interface (virtual, socketcan)")
    parser.add_argument("--channel", default=None, help="channel (default: a fresh virtual channel)")
    parser.add_argument("--fd", action="store_true", help="MIT motors on a CAN FD bus, answering with FD frames")
    parser.add_argument("--data-bitrate", type=int, default=None, metavar="BIT_S",
                        help="CAN FD data-phase bitrate [bit/s], with --fd (where the interface takes one)")
    parser.add_argument("--joint-map", default=None, help="calibration file to use (default: the mock's map)")
    parser.add_argument("--write-joint-map", default=None, help="write the joint map to this JSON file")
    parser.add_argument("--duration", type=positive_float, default=None, help="seconds to run (default: until Ctrl-C)")
    parser.set_defaults(func=run)
