"""`reach-stack can scan | check`: bus bring-up, which motors answer and whether a joint map fits them.

Both open the bus like `deploy` (--interface/--channel/--bitrate, --fd/--data-bitrate), or with
--mock start simulated motors on a virtual bus (--mock-mode, --mock-missing, --mock-swap set up a
motor in another mode, a missing motor, two motors with each other's ids). --protocol picks the
motors' protocol family (mit, or cia402: CiA 402 drives, probed by SDO reads; default: the joint
map's). The probing is library code (hal.can.scan, hal.can.check, hal.can.cia402.check); this
module parses, prints and sets the exit code.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
from collections.abc import Iterator
from dataclasses import asdict, replace
from typing import Any

from reach_stack.cli_args import positive_float
from reach_stack.errors import ReachError

_DEFAULT_IDS = "1-32"


def parse_ids(text: str) -> list[int]:
    """'1-8,12,0x20' -> [1..8, 12, 32]. Raises argparse.ArgumentTypeError saying the valid form."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            first, last = int(lo, 0), int(hi or lo, 0)
            ids.extend(range(first, last + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids like 1-32 or 1,2,5-8 (0x.. allowed), got {text!r}") from None
    if not ids or min(ids) < 1 or max(ids) > 0x7FE:
        raise argparse.ArgumentTypeError(f"ids must be in 1..0x7FE (0x7FF is Damiao's register id), got {text!r}")
    return sorted(set(ids))


def _mode_setting(text: str) -> tuple[int, str]:
    motor_id, sep, mode = text.partition("=")
    try:
        return int(motor_id, 0), mode.strip() if sep else ""
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ID=MODE, e.g. 3=pos_vel, got {text!r}") from None


def _id_pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v, 0) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two motor ids A,B, e.g. 2,3, got {text!r}") from None
    return a, b


def _swapped(joint_map: Any, pair: tuple[int, int]) -> Any:
    """`joint_map` with the (motor id, feedback id) of the motors `pair` exchanged between their joints."""
    from hal.can.joint_map import JointMap

    ids = list(joint_map.motor_ids)
    missing = [i for i in pair if i not in ids]
    if missing or pair[0] == pair[1]:
        raise ReachError(f"--mock-swap needs two different motor ids of the map ({ids}), got {list(pair)}")
    a, b = (joint_map.joints[ids.index(i)] for i in pair)
    joints = [replace(j, motor_id=b.motor_id, feedback_id=b.feedback_id) if j is a else
              replace(j, motor_id=a.motor_id, feedback_id=a.feedback_id) if j is b else j for j in joint_map.joints]
    return JointMap(joint_map.robot, joint_map.codec, tuple(joints))


def _swapped_nodes(joint_map: Any, pair: tuple[int, int]) -> Any:
    """A CiA 402 `joint_map` with the node ids `pair` exchanged between their joints."""
    from hal.can.cia402.joint_map import Cia402JointMap

    ids = list(joint_map.node_ids)
    if any(i not in ids for i in pair) or pair[0] == pair[1]:
        raise ReachError(f"--mock-swap needs two different node ids of the map ({ids}), got {list(pair)}")
    swap = {pair[0]: pair[1], pair[1]: pair[0]}
    joints = tuple(replace(j, node_id=swap.get(j.node_id, j.node_id)) for j in joint_map.joints)
    return Cia402JointMap(joint_map.robot, joints, joint_map.eds)


@contextlib.contextmanager
def _mock_cia402_bus(args: argparse.Namespace, joint_map: Any, description: Any) -> Iterator[tuple[Any, str]]:
    """Mock CiA 402 drives of `joint_map` on a virtual bus, and a bus to probe them; yields (bus, where)."""
    from hal.can.bus import open_bus
    from hal.can.cia402.mock import MockCia402Arm
    from hal.can.cia402.probe import mode_value

    mock_map = _swapped_nodes(joint_map, args.mock_swap) if args.mock_swap else joint_map
    missing = args.mock_missing or []
    for node_id in missing:
        if node_id not in mock_map.node_ids:
            raise ReachError(f"--mock-missing {node_id}: not a node id of the map ({list(mock_map.node_ids)})")
    interface = args.interface or "virtual"
    mock = MockCia402Arm(description, mock_map, interface=interface, channel=args.channel, absent=missing)
    for node_id, mode in args.mock_mode or []:
        if node_id not in mock.drives:
            raise ReachError(f"--mock-mode {node_id}={mode}: not a node id of a mock drive ({sorted(mock.drives)})")
        try:
            mock.drive(node_id).mode = mode_value(mode)
        except ValueError as exc:
            raise ReachError(f"--mock-mode {node_id}={mode}: {exc}") from None
    with mock:
        bus = open_bus(interface, mock.channel, args.bitrate)
        try:
            yield bus, f"{interface}:{mock.channel} (mock CiA 402 drives)"
        finally:
            bus.shutdown()


@contextlib.contextmanager
def _bus(args: argparse.Namespace, joint_map: Any, description: Any) -> Iterator[tuple[Any, str]]:
    """The bus to probe (and the mock motors behind it with --mock); yields (bus, 'interface:channel')."""
    from hal.can.bus import open_bus

    if args.protocol == "cia402" and args.fd:
        raise ReachError("--fd: CiA 402 drives talk classic CANopen (the canopen library has no CANopen FD): drop "
                         "--fd")
    if args.mock and args.protocol == "cia402":
        with _mock_cia402_bus(args, joint_map, description) as opened:
            yield opened
        return
    if not args.mock:
        if args.mock_mode or args.mock_missing or args.mock_swap:
            raise ReachError("--mock-mode, --mock-missing and --mock-swap set up simulated motors: add --mock")
        bus = open_bus(args.interface, args.channel, args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate)
        try:
            yield bus, f"{args.interface or '(configured)'}:{args.channel or '(configured)'}"
        finally:
            bus.shutdown()
        return
    from hal.can.mock import MockArm

    mock_map = _swapped(joint_map, args.mock_swap) if args.mock_swap else joint_map
    modes = dict(args.mock_mode or [])
    interface = args.interface or "virtual"
    mock = MockArm(description, mock_map, interface=interface, channel=args.channel, control_modes=modes,
                   fd=args.fd)
    for motor_id in args.mock_missing or []:
        if motor_id not in mock_map.motor_ids:
            raise ReachError(f"--mock-missing {motor_id}: not a motor id of the map ({list(mock_map.motor_ids)})")
        mock.bus.set_silent(motor_id)
    with mock:
        bus = open_bus(interface, mock.channel, args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate)
        try:
            yield bus, f"{interface}:{mock.channel} (mock motors)"
        finally:
            bus.shutdown()


def _robot_and_map(args: argparse.Namespace, need_map: bool) -> tuple[Any, Any]:
    """(robot, joint map) of the command; sets args.protocol to the map's where it was not given."""
    from hal.can.cia402.joint_map import Cia402JointMap, file_protocol
    from hal.can.joint_map import JointMap
    from robots.user_robot import resolve_robot

    if args.joint_map:
        found = file_protocol(args.joint_map)
        if args.protocol is not None and args.protocol != found:
            raise ReachError(f"--protocol {args.protocol}, but the joint map '{args.joint_map}' is a {found} map (its "
                             f"\"protocol\" key): drop --protocol, or pass the {args.protocol} map")
        args.protocol = found
        joint_map = (Cia402JointMap if found == "cia402" else JointMap).load(args.joint_map)
        return resolve_robot(args.robot or joint_map.robot), joint_map
    if need_map and not args.mock:
        raise ReachError("can check needs the calibration file to check: pass --joint-map FILE (or --mock to try it "
                         "on simulated motors with the robot's default map)")
    args.protocol = args.protocol or "mit"
    description = resolve_robot(args.robot or "puma560")
    maps = Cia402JointMap if args.protocol == "cia402" else JointMap
    return description, maps.default_for(description)


def _probers(args: argparse.Namespace, joint_map: Any) -> list[Any]:
    """The probers of --prober, else those of --protocol; a CiA 402 prober gets the drives' units where they
    are known (the map's EDS, or the mock drives')."""
    from hal.can.scan import get_prober, probers_for

    probers = [get_prober(n) for n in args.prober] if args.prober else probers_for(args.protocol)
    if args.protocol == "cia402" and (args.joint_map or args.mock):
        from hal.can.cia402.drive import load_drive_dictionary
        from hal.can.cia402.probe import Cia402Prober

        units = load_drive_dictionary(joint_map.eds).units
        probers = [Cia402Prober(units) if p.name == "cia402" else p for p in probers]
    return probers


def _fmt(value: Any, spec: str = "") -> str:
    if value is None:
        return "-"
    return format(value, spec) if spec else str(value)


def _print_table(header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    for line in [header, *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)).rstrip())


def _info_json(info: Any) -> dict[str, Any]:
    data = asdict(info)
    data["feedback"] = info.feedback.hex() if info.feedback is not None else None
    return data


def run_scan(args: argparse.Namespace) -> int:
    """Probe the ids and print which motors answered; exit 1 when none did."""
    from hal.can.scan import scan

    description, joint_map = _robot_and_map(args, need_map=False)
    probers = _probers(args, joint_map)
    with _bus(args, joint_map, description) as (bus, where):
        found = scan(bus, args.ids, probers, args.timeout, passive_only=args.passive)
    if args.json:
        print(json.dumps({"bus": where, "ids": [args.ids[0], args.ids[-1]], "motors": [_info_json(i) for i in found]}))
        return 0 if found else 1
    print(f"scanned ids {args.ids[0]}..{args.ids[-1]} ({len(args.ids)} ids) on {where} with "
          f"{', '.join(p.name for p in probers if p.passive or not args.passive)}:")
    if not found:
        print("no motor answered: check power, wiring and termination, that the bitrate is the drives', and the id "
              f"range (--ids); a drive in CAN FD mode needs --fd{_other_protocol_hint(args)}")
        return 1
    rows = [[str(i.motor_id), _fmt(i.feedback_id and f"0x{i.feedback_id:03X}"), i.protocol, _fmt(i.family),
             _fmt(i.control_mode), _fmt(i.model), _fmt(i.firmware), _fmt(i.hardware),
             _fmt(i.position_rad, ".4f")] for i in found]
    _print_table(["id", "feedback", "protocol", "family", "mode", "model", "firmware", "hw", "position [rad]"], rows)
    if not args.passive and any(not p.passive for p in probers):
        print("(the MIT probe disabled every motor that answered it)")
    return 0


def _other_protocol_hint(args: argparse.Namespace) -> str:
    if args.protocol == "cia402":
        return "; MIT motors need --protocol mit"
    return "; CiA 402 drives (CANopen) need --protocol cia402"


def run_check(args: argparse.Namespace) -> int:
    """Check the joint map against the motors; print a table and what to do; exit 1 when a joint fails."""
    from hal.can.check import check_joint_map

    description, joint_map = _robot_and_map(args, need_map=True)
    tolerance = math.radians(args.home_tolerance) if args.home_tolerance is not None else None
    with _bus(args, joint_map, description) as (bus, where):
        if args.protocol == "cia402":
            from hal.can.cia402.check import check_cia402_joint_map

            report = check_cia402_joint_map(bus, joint_map, description, args.timeout, tolerance)
        else:
            report = check_joint_map(bus, joint_map, description, args.timeout, tolerance, passive_only=args.passive)
    if args.json:
        print(json.dumps({"bus": where, "ok": report.ok, "required_mode": report.required_mode, "joints": [
            {"joint": j.joint, "motor_id": j.motor_id, "feedback_id": j.feedback_id, "ok": j.ok,
             "position_rad": j.position_rad, "problems": list(j.problems), "notes": list(j.notes),
             "info": _info_json(j.info) if j.info is not None else None} for j in report.joints]}))
        return 0 if report.ok else 1
    print(f"checking {report.robot}'s joint map ({report.codec}, {report.required_mode} mode) on {where}:")
    rows = []
    for index, j in enumerate(report.joints):
        lower, upper = (math.degrees(float(a[index])) for a in (description.lower, description.upper))
        mode = j.info.control_mode if j.info is not None else None
        rows.append([j.joint, str(j.motor_id), f"0x{j.feedback_id:03X}", _fmt(mode),
                     _fmt(j.position_rad and math.degrees(j.position_rad), ".1f"), f"[{lower:.0f}, {upper:.0f}]",
                     "ok" if j.ok else "FAIL"])
    _print_table(["joint", "id", "feedback", "mode", "position [deg]", "limits [deg]", "result"], rows)
    for j in report.joints:
        for note in j.notes:
            print(f"  note: joint '{j.joint}': {note}")
    if report.ok:
        if args.protocol == "cia402":
            print(f"all {len(report.joints)} drives answer: CiA 402, cyclic synchronous position mode supported "
                  "(connect sets it), no fault, inside the joint limits")
        else:
            print(f"all {len(report.joints)} motors answer, in {report.required_mode} mode, inside the joint limits")
        if tolerance is None:
            print("(with the arm resting at home, --home-tolerance DEG also catches two motors with swapped ids)")
        return 0
    print(f"{len(report.problems)} problem(s):")
    for problem in report.problems:
        print(f"  - {problem}")
    return 1


def _bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", default=None, help="python-can interface (socketcan, pcan, ...; default: "
                        "python-can's configuration, virtual with --mock)")
    parser.add_argument("--channel", default=None, help="python-can channel (e.g. can0)")
    parser.add_argument("--bitrate", type=int, default=None, help="CAN bitrate [bit/s] (nominal rate with --fd)")
    parser.add_argument("--protocol", choices=("mit", "cia402"), default=None,
                        help="the motors' protocol: mit (MIT actuator frames) or cia402 (CiA 402 drives over CANopen, "
                             "SDO reads; node ids 1..127); default: the joint map's, mit without one")
    parser.add_argument("--fd", action="store_true", help="open the bus as CAN FD and probe with FD frames")
    parser.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data-phase bitrate [bit/s]")
    parser.add_argument("--timeout", type=positive_float, default=0.05,
                        help="seconds to wait for the answers to each probe round (default 0.05)")
    parser.add_argument("--passive", action="store_true",
                        help="read-only probes only (Damiao register reads): no frame that disables a drive")
    parser.add_argument("--robot", default=None, help="catalogue robot or user robot config (default: the joint "
                        "map's robot; puma560 without a map)")
    parser.add_argument("--joint-map", default=None, help="calibration file (MIT: motor ids, models, directions; "
                        "CiA 402: node ids, directions, EDS; told apart by its \"protocol\" key)")
    parser.add_argument("--mock", action="store_true", help="start simulated motors of the map on a virtual bus")
    parser.add_argument("--mock-mode", type=_mode_setting, action="append", metavar="ID=MODE",
                        help="with --mock: that motor runs in another mode (MIT: pos_vel, vel, pos_force; CiA "
                             "402: pp, pv, csv, ... or a number); repeatable")
    parser.add_argument("--mock-missing", type=int, action="append", metavar="ID",
                        help="with --mock: that motor does not answer; repeatable")
    parser.add_argument("--mock-swap", type=_id_pair, default=None, metavar="A,B",
                        help="with --mock: motors A and B carry each other's ids (a swapped pair)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `can` with `scan` and `check`."""
    parser = subparsers.add_parser(
        "can", help="CAN bus bring-up: find the motors (scan), check a joint map against them (check)",
        description="Probe a CAN bus for motors and check a calibration file against them, before `deploy`.")
    sub = parser.add_subparsers(dest="can_command", metavar="COMMAND")
    scan = sub.add_parser(
        "scan", help="which motor ids answer: protocol, family, mode, model, firmware",
        description="Probe --ids with the probers of --protocol: mit (Damiao register reads, then an MIT disable "
                    "frame per id: motors that answer go limp; --passive skips it) or cia402 (SDO reads of device "
                    "type, name, versions and mode of operation: read-only). Exit 1 when no motor answers.")
    scan.add_argument("--ids", type=parse_ids, default=parse_ids(_DEFAULT_IDS),
                      help=f"motor ids to probe, e.g. 1-32 or 1,2,5-8 (default {_DEFAULT_IDS})")
    scan.add_argument("--prober", action="append", default=None, metavar="NAME",
                      help="only this prober (damiao, mit, cia402, or one registered by a backend); "
                           "repeatable")
    _bus_arguments(scan)
    scan.set_defaults(func=run_scan)
    check = sub.add_parser(
        "check", help="every mapped motor answers, in the expected mode, inside the joint limits",
        description="Probe the motors of a joint map and check each: it answers, on the map's feedback id, in the "
                    "control mode the arm drives, with the map's motor-model ranges and a position inside the joint "
                    "limits. The MIT probe disables each motor (support the arm); a CiA 402 map (--protocol cia402, "
                    "or its file's \"protocol\") is checked by SDO reads: every node answers, is a CiA 402 drive "
                    "with CSP, without a fault, inside the limits. Exit 1 with what to do when a joint fails.")
    check.add_argument("--home-tolerance", type=positive_float, default=None, metavar="DEG",
                       help="also require every joint within DEG of the robot's home pose (finds swapped ids when "
                            "the arm rests at home)")
    _bus_arguments(check)
    check.set_defaults(func=run_check)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)
