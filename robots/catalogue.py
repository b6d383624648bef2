"""The robot catalogue: Unimation Puma 560 and Mitsubishi RV-6SL, and a registry by name.

Sources
-------
- Puma 560: standard-DH model of P. Corke, Robotics Toolbox for MATLAB/Python
  (`mdl_puma560` / `roboticstoolbox.models.DH.Puma560`), after Armstrong, Khatib and
  Burdick (1986) with Corke's d3 = 0.15005 m. Joint limits from the same model.
  Corke gives no rate limits; the defaults below are documented choices (about the
  Puma's rated speeds, ~1 m/s at the tool).
- RV-6SL: the model shipped with the Robotics Library (roboticslibrary.org,
  `examples/rlmdl/mitsubishi-rv6sl.xml`), the simulator the paper used; max joint
  speeds from Mitsubishi's RV-6S/6SL specification sheet. The sheet gives no
  acceleration or jerk; defaults are documented below.

Acceleration and jerk defaults, where a source has none: acceleration = 4 x velocity
per second, jerk = 40 x velocity per second² (reach full speed in ~0.25 s with a
smooth ramp). A real deployment should override these from the drive's data.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from robots.description import DHRow, RobotDescription
from robots.errors import UnknownRobotError

ACCEL_PER_VELOCITY_1_S = 4.0
JERK_PER_VELOCITY_1_S2 = 40.0

_REGISTRY: dict[str, Callable[[], RobotDescription]] = {}


def register_robot(name: str, factory: Callable[[], RobotDescription]) -> None:
    """Add a robot factory under `name` (a user's arm can be registered too)."""
    _REGISTRY[name] = factory


def list_robots() -> list[str]:
    """Names of all registered robots, sorted."""
    return sorted(_REGISTRY)


def get_robot(name: str) -> RobotDescription:
    """The description registered under `name`.

    Raises UnknownRobotError listing the known names.
    """
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise UnknownRobotError(
            f"unknown robot '{name}'; known robots: {', '.join(list_robots())} "
            "(or pass a user robot config file, see `reach-stack robots --help`)"
        ) from None
    return factory()


def _deg(values: list[float]) -> tuple[float, ...]:
    return tuple(float(np.deg2rad(v)) for v in values)


def _rates(velocity_rad_s: tuple[float, ...]) -> dict[str, tuple[float, ...]]:
    v = np.asarray(velocity_rad_s)
    return {
        "max_velocity_rad_s": tuple(float(x) for x in v),
        "max_acceleration_rad_s2": tuple(float(x) for x in v * ACCEL_PER_VELOCITY_1_S),
        "max_jerk_rad_s3": tuple(float(x) for x in v * JERK_PER_VELOCITY_1_S2),
    }


def puma560() -> RobotDescription:
    """Unimation Puma 560, standard DH (Corke). q = 0 is the source's zero pose."""
    d = [0.6718, 0.0, 0.15005, 0.4318, 0.0, 0.0]
    a = [0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0]
    alpha = _deg([90, 0, -90, 90, -90, 0])
    rows = tuple(DHRow(d_m=di, a_m=ai, alpha_rad=al) for di, ai, al in zip(d, a, alpha, strict=True))
    return RobotDescription(
        name="puma560",
        source="Corke, Robotics Toolbox, Puma560 standard DH (Armstrong et al. 1986)",
        joint_names=tuple(f"joint{i}" for i in range(1, 7)),
        lower_rad=_deg([-160, -45, -225, -110, -100, -266]),
        upper_rad=_deg([160, 225, 45, 170, 100, 266]),
        # documented defaults (Corke has none): ~115 deg/s on the major axes, faster wrist.
        **_rates(_deg([115, 115, 115, 230, 230, 230])),
        # Corke's nominal working pose q_n = (0, 45, 180, 0, 45, 0) deg, with q3 written
        # inside its limits as -180 deg: wrist 0.6 m in front of the base at 0.66 m height
        # (shoulder height 0.67 m), tool axis pointing forward, every joint >= 45 deg from a limit.
        home_rad=_deg([0, 45, -180, 0, 45, 0]),
        policy_joints=(0, 1, 2),
        link_radii_m=(0.09, 0.07, 0.06, 0.045, 0.04, 0.03),
        dh=rows,
    )


def rv6sl() -> RobotDescription:
    """Mitsubishi RV-6SL as modelled by the Robotics Library (the paper's simulator)."""
    d = [0.35, 0.0, 0.0, 0.425, 0.0, 0.085]
    a = [0.085, 0.38, 0.10, 0.0, 0.0, 0.0]
    alpha = _deg([-90, 0, -90, 90, 90, 0])
    offset = _deg([0, -90, -90, 0, 180, 0])
    rows = tuple(
        DHRow(d_m=di, a_m=ai, alpha_rad=al, theta_offset_rad=th)
        for di, ai, al, th in zip(d, a, alpha, offset, strict=True)
    )
    return RobotDescription(
        name="rv6sl",
        source="Robotics Library mitsubishi-rv6sl model; speeds from Mitsubishi RV-6SL spec",
        joint_names=tuple(f"joint{i}" for i in range(1, 7)),
        lower_rad=_deg([-170, -92, -129, -160, -120, -360]),
        upper_rad=_deg([170, 135, 166, 160, 120, 360]),
        **_rates(_deg([250, 267, 267, 352, 450, 660])),
        # flange 0.77 m in front of the base at 0.51 m (shoulder 0.35 m), tool pointing forward
        # and down; every joint >= 76 deg from a limit.
        home_rad=_deg([0, 30, 90, 0, 0, 0]),
        policy_joints=(0, 1, 2),
        link_radii_m=(0.09, 0.07, 0.06, 0.045, 0.04, 0.03),
        dh=rows,
    )


register_robot("puma560", puma560)
register_robot("rv6sl", rv6sl)
