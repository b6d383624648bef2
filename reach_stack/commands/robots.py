"""`reach-stack robots ...`: the catalogue, one robot's description, its URDF, FK and IK.

Angles on the command line are degrees, lengths metres. ROBOT is a registered name or the
path of a user robot config (.toml / .json, see robots.user_robot). Every command takes --json.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from reach_stack.cli_args import nonneg_int, positive_float
from reach_stack.errors import ReachError
from robots.catalogue import list_robots
from robots.description import RobotDescription, scaled
from robots.kinematics import LIMIT_TOLERANCE_RAD, Kinematics
from robots.urdf import write_urdf
from robots.user_robot import resolve_robot
from robots.workspace import wrist_centre_reach_m

ROBOT_HELP = "registered robot name or path to a user robot config (.toml/.json)"


def _emit(args: argparse.Namespace, payload: dict[str, Any] | list[Any], text: str) -> None:
    print(json.dumps(payload, indent=2) if getattr(args, "json", False) else text)


def _robot(args: argparse.Namespace) -> RobotDescription:
    desc = resolve_robot(args.robot)
    scale = getattr(args, "scale", None)
    return scaled(desc, scale[0] if len(scale) == 1 else scale) if scale else desc


def _deg(values: np.ndarray) -> list[float]:
    return [round(float(v), 6) for v in np.rad2deg(values)]


def _reach(desc: RobotDescription) -> float | None:
    return wrist_centre_reach_m(desc) if desc.dh is not None else None


def _fmt(values: list[float], width: int = 8) -> str:
    return " ".join(f"{v:{width}.3f}" for v in values)


def _angles_rad(desc: RobotDescription, q_deg: list[float], flag: str) -> np.ndarray:
    """Joint angles given in degrees on the command line, in radians, after checking them.

    Raises ReachError naming `flag` for a wrong count, a NaN/inf or an angle outside the joint limits.
    """
    if len(q_deg) != desc.n_joints:
        raise ReachError(f"{flag}: {desc.label} needs {desc.n_joints} joint values [deg] "
                         f"({', '.join(desc.joint_names)}), got {len(q_deg)}")
    lower, upper = np.rad2deg(desc.lower), np.rad2deg(desc.upper)
    tolerance = np.rad2deg(LIMIT_TOLERANCE_RAD)
    for name, value, lo, hi in zip(desc.joint_names, q_deg, lower, upper, strict=True):
        if not np.isfinite(value):
            raise ReachError(f"{flag}: joint '{name}' = {value} is not an angle; give a finite number of degrees")
        if not lo - tolerance <= value <= hi + tolerance:
            raise ReachError(f"{flag}: joint '{name}' = {value:.6g} deg is outside its limits "
                             f"[{lo:.3f}, {hi:.3f}] deg; give angles within the limits "
                             f"(`reach-stack robots show {desc.name}` lists them)")
    return np.deg2rad(np.asarray(q_deg, dtype=float))


def cmd_list(args: argparse.Namespace) -> int:
    """Print the catalogue: name, joint count, wrist-centre reach, source."""
    rows = []
    for name in list_robots():
        desc = resolve_robot(name)
        rows.append({"name": name, "joints": desc.n_joints, "reach_m": _reach(desc), "source": desc.source})
    lines = [f"{'name':<10} {'joints':>6} {'reach_m':>8}  source"]
    lines += [f"{r['name']:<10} {r['joints']:>6} {r['reach_m']:>8.4f}  {r['source']}" for r in rows]
    _emit(args, rows, "\n".join(lines))
    return 0


def describe(desc: RobotDescription) -> dict[str, Any]:
    """A robot description as plain data (degrees, metres) for `show`."""
    return {
        "name": desc.label,
        "source": desc.source,
        "joint_names": list(desc.joint_names),
        "dh": None if desc.dh is None else [
            {"d_m": r.d_m, "a_m": r.a_m, "alpha_deg": float(np.rad2deg(r.alpha_rad)),
             "theta_offset_deg": float(np.rad2deg(r.theta_offset_rad))} for r in desc.dh
        ],
        "lower_deg": _deg(desc.lower),
        "upper_deg": _deg(desc.upper),
        "max_velocity_deg_s": _deg(desc.max_velocity),
        "max_acceleration_deg_s2": _deg(desc.max_acceleration),
        "max_jerk_deg_s3": _deg(desc.max_jerk),
        "home_deg": _deg(desc.home),
        "policy_joints": [desc.joint_names[j] for j in desc.policy_joints],
        "ee_frame": desc.ee_frame,
        "urdf_path": desc.urdf_path,
        "wrist_centre_reach_m": _reach(desc),
    }


def cmd_show(args: argparse.Namespace) -> int:
    """Print one robot: DH table, limits and rates in degrees, home, reach."""
    info = describe(_robot(args))
    lines = [f"{info['name']}: {info['source']}"]
    if info["dh"] is not None:
        lines.append(f"{'joint':<8} {'d_m':>8} {'a_m':>8} {'alpha°':>8} {'offset°':>8}")
        lines += [f"{n:<8} {r['d_m']:8.4f} {r['a_m']:8.4f} {r['alpha_deg']:8.1f} {r['theta_offset_deg']:8.1f}"
                  for n, r in zip(info["joint_names"], info["dh"], strict=True)]
    else:
        lines.append(f"URDF: {info['urdf_path']}")
    for key in ("lower_deg", "upper_deg", "max_velocity_deg_s", "max_acceleration_deg_s2",
                "max_jerk_deg_s3", "home_deg"):
        lines.append(f"{key:<24}{_fmt(info[key], 9)}")
    lines.append(f"policy joints: {', '.join(info['policy_joints'])}; end effector: {info['ee_frame']}")
    reach = info["wrist_centre_reach_m"]
    lines.append("wrist-centre reach: " + (f"{reach:.4f} m" if reach is not None else "n/a (URDF)"))
    _emit(args, info, "\n".join(lines))
    return 0


def cmd_urdf(args: argparse.Namespace) -> int:
    """Write the robot's URDF to -o FILE (atomically)."""
    desc = _robot(args)
    path = write_urdf(desc, args.output)
    _emit(args, {"robot": desc.label, "path": str(path)}, f"wrote {path} ({desc.label})")
    return 0


def cmd_fk(args: argparse.Namespace) -> int:
    """Print the end-effector position [m] (and pose) for joint angles in degrees."""
    desc = _robot(args)
    pose = Kinematics(desc).fk_pose(_angles_rad(desc, args.q, "--q"))
    payload = {"robot": desc.label, "q_deg": list(args.q), "position_m": pose[:3, 3].tolist(),
               "pose": pose.tolist()}
    rows = "\n".join(_fmt(r, 9) for r in pose.tolist())
    text = f"position_m: {_fmt(pose[:3, 3].tolist(), 9)}\npose:\n{rows}"
    _emit(args, payload, text)
    return 0


def cmd_ik(args: argparse.Namespace) -> int:
    """Solve IK for a position target [m]; exit 1 (closest distance reported) when unreachable."""
    desc = _robot(args)
    joints = desc.policy_joints if args.joints == "policy" else None
    q0 = None if args.q0 is None else _angles_rad(desc, args.q0, "--q0")
    res = Kinematics(desc).ik(args.target, q0=q0, joints=joints, tol_m=args.tol_m, seed=args.seed)
    payload = {"robot": desc.label, "target_m": list(args.target), "q_deg": _deg(res.q),
               "success": res.success, "residual_m": res.residual_m, "iterations": res.iterations}
    text = (f"q_deg: {_fmt(payload['q_deg'])}\nsuccess: {res.success}\n"
            f"residual_m: {res.residual_m:.3g}\niterations: {res.iterations}")
    _emit(args, payload, text)
    if not res.success:
        print(f"error: target {list(args.target)} m is unreachable for {desc.label} within the joint limits; "
              f"closest distance {res.residual_m:.4f} m (tolerance {args.tol_m} m)", file=sys.stderr)
        return 1
    return 0


def _json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                        help="print machine-readable JSON")


NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-inf(inity)?$", re.IGNORECASE)
"""What argparse must read as a value, not an option: '-1', '-.5', '-1e308', '-inf'."""


def _robot_args(parser: argparse.ArgumentParser) -> None:
    # argparse's own pattern takes '-1e308' for an option name; these parsers have no option that looks like
    # a number, so every negative number is a value (--q -1e308 ..., --target -0.3 ...)
    parser._negative_number_matcher = NEGATIVE_NUMBER
    parser.add_argument("robot", metavar="ROBOT", help=ROBOT_HELP)
    parser.add_argument("--scale", type=float, nargs="+", metavar="S",
                        help="link-length factor: one for all links or one per joint (DH robots)")
    _json_flag(parser)


def _add_show(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("show", help="DH table, limits (degrees), rates, reach",
                       description="Print one robot's description.")
    _robot_args(p)
    p.set_defaults(func=cmd_show)


def _add_urdf(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("urdf", help="write the robot's URDF", description="Write the URDF (atomically).")
    _robot_args(p)
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="URDF file to write")
    p.set_defaults(func=cmd_urdf)


def _add_fk(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fk", help="forward kinematics: degrees in, metres out",
                       description="End-effector position and pose for the given joint angles.")
    _robot_args(p)
    p.add_argument("--q", type=float, nargs="+", required=True, metavar="DEG", help="joint angles [deg]")
    p.set_defaults(func=cmd_fk)


def _add_ik(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ik", help="inverse kinematics for a position target [m]",
                       description="Damped-least-squares IK within the joint limits; exit 1 if unreachable.")
    _robot_args(p)
    p.add_argument("--target", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"),
                   help="target position [m] in the base frame")
    p.add_argument("--q0", type=float, nargs="+", metavar="DEG", help="start angles [deg] (default: home)")
    p.add_argument("--joints", choices=("all", "policy"), default="all",
                   help="move all joints or only the policy joints (others stay at q0)")
    p.add_argument("--tol-m", type=positive_float, default=1e-4, help="position tolerance [m] (default 1e-4)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the random restarts")
    p.set_defaults(func=cmd_ik)


SUBCOMMANDS: dict[str, Callable[[argparse._SubParsersAction], None]] = {
    "show": _add_show, "urdf": _add_urdf, "fk": _add_fk, "ik": _add_ik,
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `robots` (lists the catalogue) with its sub-commands show, urdf, fk and ik."""
    parser = subparsers.add_parser(
        "robots", help="robot catalogue, descriptions, URDF, FK and IK",
        description=f"List the robot catalogue, or a sub-command. ROBOT: {ROBOT_HELP}.",
    )
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")
    sub = parser.add_subparsers(dest="robots_command", metavar="COMMAND")
    for add in SUBCOMMANDS.values():
        add(sub)
    parser.set_defaults(func=cmd_list)
