"""A user's own arm: a URDF file plus a small config (TOML or JSON) naming what the policy moves.

Example `my_arm.toml` (paths relative to the config file; per-joint overrides are optional,
limits and velocity otherwise come from the URDF's <limit> tags)::

    name = "my_arm"                      # default: the config file's stem
    urdf = "my_arm.urdf"
    ee_link = "tool0"                    # the end-effector link
    policy_joints = ["shoulder_pan", "shoulder_lift", "elbow"]

    [joints.elbow]                       # any of the keys in JOINT_OVERRIDE_KEYS
    lower_deg = -150
    upper_deg = 150
    max_velocity_deg_s = 120
    home_deg = 90

    [camera]                             # optional: the sim camera [m, base frame]
    eye_m = [1.2, -1.0, 1.0]
    look_at_m = [0.3, 0.0, 0.4]

Without [camera] the sim camera is framed from the arm's reach, as the catalogue arms are
(hal.sim.scene.default_camera_pose); either way it must see the end effector at home.
The name (letters, digits, _ . + -; not a catalogue robot's) is what policy files and run folders
record: a policy trained on this arm is refused for any other. A run's config.json keeps the config
file's absolute path, so `reach-stack train --resume` finds the arm again from any folder.

The robot's joints are the revolute joints on the chain from the URDF root to `ee_link`. A joint's
<axis xyz> may have any length: it is normalised, as the URDF spec's readers (urdfdom, Pinocchio,
pybullet, KDL) do; a zero (or shorter than MIN_AXIS_NORM) or malformed axis is refused: it
defines no rotation. A joint without <axis> turns about x (the URDF default).
Acceleration and jerk default to the catalogue's documented multiples of the velocity limit;
home defaults to 0 (or the middle of the range when 0 lies outside it). The policy joints must move
the end effector at least MIN_POLICY_MOTION_M within their limits, or no target could be reached.
"""

from __future__ import annotations

import json
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from robots.catalogue import ACCEL_PER_VELOCITY_1_S, JERK_PER_VELOCITY_1_S2, get_robot, list_robots
from robots.description import CameraPose, RobotDescription
from robots.errors import RobotConfigError, UnknownRobotError

CONFIG_KEYS = ("name", "urdf", "ee_link", "policy_joints", "joints", "camera")
CAMERA_KEYS = ("eye_m", "look_at_m")
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")  # what policy files accept as a robot name
MIN_POLICY_MOTION_M = 0.05  # policy joints that move the tool less leave no target to tell from home
JOINT_OVERRIDE_KEYS = {
    "lower_deg": "lower_rad",
    "upper_deg": "upper_rad",
    "max_velocity_deg_s": "max_velocity_rad_s",
    "max_acceleration_deg_s2": "max_acceleration_rad_s2",
    "max_jerk_deg_s3": "max_jerk_rad_s3",
    "home_deg": "home_rad",
}
CONFIG_SUFFIXES = (".toml", ".json")
MIN_AXIS_NORM = 1e-6  # a shorter <axis xyz> is a typo for a direction, not a direction


def _read_config(path: Path) -> dict[str, Any]:
    """The config file's table; raises RobotConfigError for a missing or unparsable file."""
    if not path.is_file():
        raise RobotConfigError(f"robot config file {path} not found")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix == ".json":
            data = json.loads(text)
        elif path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            raise RobotConfigError(f"robot config {path}: use a {' or '.join(CONFIG_SUFFIXES)} file")
    except (json.JSONDecodeError, ValueError) as exc:  # tomllib.TOMLDecodeError is a ValueError
        raise RobotConfigError(f"robot config {path} is not valid {path.suffix[1:].upper()}: {exc}") from None
    if not isinstance(data, dict):
        raise RobotConfigError(f"robot config {path}: expected a table of keys {list(CONFIG_KEYS)}")
    unknown = sorted(set(data) - set(CONFIG_KEYS))
    if unknown:
        raise RobotConfigError(
            f"robot config {path}: unknown keys {unknown}; valid keys: {list(CONFIG_KEYS)}"
        )
    for key in ("urdf", "ee_link", "policy_joints"):
        if key not in data:
            raise RobotConfigError(f"robot config {path}: missing required key '{key}'")
    return data


def _float_attr(elem: ET.Element, attr: str, where: str) -> float | None:
    raw = elem.get(attr)
    if raw is None:
        return None
    try:
        value = float(raw)
    except ValueError:
        raise RobotConfigError(f"{where}: {attr}='{raw}' is not a number") from None
    if not np.isfinite(value):
        raise RobotConfigError(f"{where}: {attr}='{raw}' must be finite")
    return value


def _parse_urdf(urdf: Path) -> ET.Element:
    if not urdf.is_file():
        raise RobotConfigError(f"URDF file {urdf} not found")
    try:
        root = ET.parse(urdf).getroot()
    except ET.ParseError as exc:
        raise RobotConfigError(f"URDF {urdf} is not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise RobotConfigError(f"URDF {urdf}: root element is <{root.tag}>, expected <robot>")
    return root


def chain_joints(root: ET.Element, urdf: Path, ee_link: str) -> tuple[str, list[ET.Element]]:
    """(root link, movable joints from the root to `ee_link` in order); raises RobotConfigError."""
    links = {link.get("name") for link in root.findall("link")}
    if ee_link not in links:
        raise RobotConfigError(f"URDF {urdf} has no link '{ee_link}' (ee_link); links: {sorted(links)}")
    by_child: dict[str, ET.Element] = {}
    for joint in root.findall("joint"):
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None or not joint.get("name"):
            raise RobotConfigError(f"URDF {urdf}: every <joint> needs a name, <parent> and <child>")
        by_child[child.get("link", "")] = joint
    roots = sorted(links - set(by_child))
    if len(roots) != 1:
        raise RobotConfigError(f"URDF {urdf}: expected one root link, found {roots}")
    chain, link = [], ee_link
    while link in by_child:
        joint = by_child[link]
        chain.append(joint)
        link = joint.find("parent").get("link", "")
        if len(chain) > len(by_child):
            raise RobotConfigError(f"URDF {urdf}: the joints form a loop")
    movable = [j for j in reversed(chain) if j.get("type") != "fixed"]
    for joint in movable:
        if joint.get("type") != "revolute":
            raise RobotConfigError(
                f"URDF {urdf}: joint '{joint.get('name')}' is {joint.get('type')}; only revolute joints "
                "with <limit lower upper velocity> are supported on the arm's chain"
            )
    if not movable:
        raise RobotConfigError(f"URDF {urdf}: no revolute joint between the root and '{ee_link}'")
    return roots[0], movable


def joint_axis(joint: ET.Element, urdf: Path) -> np.ndarray:
    """The unit rotation axis of a revolute joint (its <axis xyz>, normalised; x without one).

    Raises RobotConfigError naming the file and joint for an axis that is not three finite numbers or
    is shorter than MIN_AXIS_NORM.
    """
    element = joint.find("axis")
    if element is None:
        return np.array([1.0, 0.0, 0.0])
    raw = element.get("xyz", "1 0 0")
    where = f"URDF {urdf}, joint '{joint.get('name')}' <axis xyz='{raw}'>"
    try:
        axis = np.array([float(v) for v in raw.split()])
    except ValueError:
        axis = np.array([])
    if axis.shape != (3,) or not np.isfinite(axis).all():
        raise RobotConfigError(f"{where}: give three finite numbers, the joint's rotation axis in its frame")
    norm = float(np.linalg.norm(axis))
    if norm < MIN_AXIS_NORM:
        raise RobotConfigError(f"{where}: the axis is zero, so the joint rotates about nothing; give the "
                               "direction it turns about, e.g. xyz='0 0 1'")
    return axis / norm


def _urdf_limits(joint: ET.Element, urdf: Path) -> dict[str, float | None]:
    where = f"URDF {urdf}, joint '{joint.get('name')}' <limit>"
    limit = joint.find("limit")
    if limit is None:
        return {"lower_rad": None, "upper_rad": None, "max_velocity_rad_s": None}
    return {
        "lower_rad": _float_attr(limit, "lower", where),
        "upper_rad": _float_attr(limit, "upper", where),
        "max_velocity_rad_s": _float_attr(limit, "velocity", where),
    }


def _joint_overrides(data: dict[str, Any], names: list[str], path: Path) -> dict[str, dict[str, float]]:
    table = data.get("joints", {})
    if not isinstance(table, dict):
        raise RobotConfigError(f"robot config {path}: 'joints' must be a table of joint-name tables")
    out: dict[str, dict[str, float]] = {}
    for name, keys in table.items():
        if name not in names:
            raise RobotConfigError(
                f"robot config {path}: [joints.{name}] is not an arm joint; joints: {names}"
            )
        if not isinstance(keys, dict):
            raise RobotConfigError(f"robot config {path}: [joints.{name}] must be a table")
        bad = sorted(set(keys) - set(JOINT_OVERRIDE_KEYS))
        if bad:
            raise RobotConfigError(
                f"robot config {path}: [joints.{name}] unknown keys {bad}; valid: {list(JOINT_OVERRIDE_KEYS)}"
            )
        try:
            out[name] = {JOINT_OVERRIDE_KEYS[k]: float(np.deg2rad(float(v))) for k, v in keys.items()}
        except (TypeError, ValueError):
            raise RobotConfigError(f"robot config {path}: [joints.{name}] values must be numbers") from None
    return out


def _joint_values(joint: ET.Element, urdf: Path, override: dict[str, float]) -> dict[str, float]:
    name = joint.get("name")
    values = {**_urdf_limits(joint, urdf), **override}
    for key, what in (("lower_rad", "lower_deg"), ("upper_rad", "upper_deg"),
                      ("max_velocity_rad_s", "max_velocity_deg_s")):
        if values.get(key) is None or (key == "max_velocity_rad_s" and values[key] <= 0):
            raise RobotConfigError(
                f"joint '{name}': URDF {urdf} gives no usable {key.split('_rad')[0].replace('_', ' ')}; "
                f"add it to the URDF <limit> or set {what} under [joints.{name}]"
            )
    velocity = values["max_velocity_rad_s"]
    values.setdefault("max_acceleration_rad_s2", velocity * ACCEL_PER_VELOCITY_1_S)
    values.setdefault("max_jerk_rad_s3", velocity * JERK_PER_VELOCITY_1_S2)
    lo, hi = values["lower_rad"], values["upper_rad"]
    values.setdefault("home_rad", 0.0 if lo <= 0.0 <= hi else (lo + hi) / 2)
    return values


def load_user_robot(config_path: str | os.PathLike) -> RobotDescription:
    """A RobotDescription from a user's config file and the URDF it names.

    Raises RobotConfigError naming the file, key or joint that is missing or malformed.
    """
    path = Path(config_path).expanduser().resolve()
    data = _read_config(path)
    urdf = (path.parent / str(data["urdf"])).resolve()
    ee_link = str(data["ee_link"])
    root_link, joints = chain_joints(_parse_urdf(urdf), urdf, ee_link)
    for joint in joints:
        joint_axis(joint, urdf)
    names = [j.get("name") for j in joints]
    policy = data["policy_joints"]
    if not isinstance(policy, list) or not policy or any(p not in names for p in policy):
        raise RobotConfigError(
            f"robot config {path}: policy_joints {policy!r} must be a list of joint names from {names}"
        )
    twice = sorted({p for p in policy if policy.count(p) > 1})
    if twice:
        raise RobotConfigError(f"robot config {path}: policy_joints names {', '.join(map(repr, twice))} more than "
                               "once; list each joint the policy moves once")
    name = _robot_name(data, path)
    camera = _camera(data, path)
    overrides = _joint_overrides(data, names, path)
    per_joint = [_joint_values(j, urdf, overrides.get(j.get("name"), {})) for j in joints]

    def column(key: str) -> tuple[float, ...]:
        return tuple(float(v[key]) for v in per_joint)

    desc = RobotDescription(
        name=name,
        source=f"user URDF {urdf} with config {path}",
        joint_names=tuple(names),
        lower_rad=column("lower_rad"),
        upper_rad=column("upper_rad"),
        max_velocity_rad_s=column("max_velocity_rad_s"),
        max_acceleration_rad_s2=column("max_acceleration_rad_s2"),
        max_jerk_rad_s3=column("max_jerk_rad_s3"),
        home_rad=column("home_rad"),
        policy_joints=tuple(names.index(p) for p in policy),
        ee_frame=ee_link,
        urdf_path=str(urdf),
        base_link=root_link,
        camera=camera,
    )
    _check_loads(desc)
    _check_policy_motion(desc, policy, path)
    return desc


def _robot_name(data: dict[str, Any], path: Path) -> str:
    """The config's robot name (default: the file's stem); raises RobotConfigError for one that policy files
    cannot record or that a catalogue robot has."""
    name = str(data.get("name", path.stem))
    where = f"robot config {path}: name '{name}'" + ("" if "name" in data else " (the file's stem)")
    if NAME_PATTERN.fullmatch(name) is None:
        raise RobotConfigError(f"{where} is not a robot name: use letters, digits and _ . + - (at most 64, "
                               "starting with a letter or digit), e.g. name = \"my_arm\"")
    if name in list_robots():
        raise RobotConfigError(f"{where} is a catalogue robot's; give the arm its own name, e.g. name = "
                               f"\"my_{name}\", so its policies are not mistaken for the catalogue arm's")
    return name


def _camera(data: dict[str, Any], path: Path) -> CameraPose | None:
    """The config's [camera] table as a CameraPose (None without one); raises RobotConfigError."""
    table = data.get("camera")
    if table is None:
        return None
    if not isinstance(table, dict) or set(table) != set(CAMERA_KEYS):
        raise RobotConfigError(f"robot config {path}: [camera] needs exactly the keys {list(CAMERA_KEYS)} "
                               "(three numbers each, metres in the base frame), or leave it out to frame the arm "
                               "from its reach")
    try:
        eye, look = (tuple(float(v) for v in table[k]) for k in CAMERA_KEYS)
        return CameraPose(eye_m=eye, look_at_m=look)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise RobotConfigError(f"robot config {path}: [camera] {exc}") from None


def _check_policy_motion(desc: RobotDescription, policy: list[str], path: Path) -> None:
    """Raise RobotConfigError when the policy joints barely move the end effector (no target to reach)."""
    from robots.workspace import policy_motion_m

    moved = policy_motion_m(desc)
    if moved < MIN_POLICY_MOTION_M:
        raise RobotConfigError(
            f"robot config {path}: the policy joints {policy} move the end effector '{desc.ee_frame}' at most "
            f"{moved * 100:.2f} cm from home within their limits (under {MIN_POLICY_MOTION_M * 100:g} cm), so "
            "there is no target to reach: check the URDF's link lengths (<origin xyz>) and axes, and choose "
            "policy_joints that move the tool"
        )


def _check_loads(desc: RobotDescription) -> None:
    """Fail now, with the file named, if Pinocchio cannot build the arm."""
    from robots.kinematics import Kinematics

    Kinematics(desc)


def is_user_robot(name_or_path: str | os.PathLike) -> bool:
    """Whether `name_or_path` names a user robot config (not a catalogue name): a .toml/.json path or a file."""
    text = str(name_or_path)
    if text in list_robots():
        return False
    path = Path(text).expanduser()
    return path.suffix in CONFIG_SUFFIXES or path.is_file()


def robot_spec(name_or_path: str | os.PathLike) -> str:
    """What a run records as its robot: the catalogue name, or the user config's absolute path (so the run
    resumes from any folder). Raises nothing; `resolve_robot` checks it."""
    text = str(name_or_path)
    return str(Path(text).expanduser().resolve()) if is_user_robot(text) else text


def resolve_robot(name_or_path: str | os.PathLike) -> RobotDescription:
    """A registered robot by name, or a user robot from a .toml/.json config path.

    Raises UnknownRobotError (listing the known names, saying a config path works too) or RobotConfigError.
    """
    text = str(name_or_path)
    if is_user_robot(text):
        return load_user_robot(Path(text).expanduser())
    if text not in list_robots():
        raise UnknownRobotError(
            f"unknown robot '{text}': not a catalogue robot and not a file; known robots: {', '.join(list_robots())}; "
            f"or pass the path of a user robot config ({' or '.join(CONFIG_SUFFIXES)}: a URDF plus the joints the "
            "policy moves, documented in robots/user_robot.py)"
        )
    return get_robot(text)
