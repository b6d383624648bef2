"""Domain randomisation of training episodes: what may vary (`Randomisation`), one episode's values
(`EpisodeDraw`) and how they are put into a simulated scene (`SceneRandomiser`).

Per episode, around the nominal setup: each link's length (the d and a of each DH row, one factor per row),
the camera pose (the eye moved along the world axes, the view turned in yaw, pitch and roll; the camera stays
framed on the run's arm however its links are drawn, as a real camera does), the light (direction and
strength), the colours of target, tool marker, floor and arm, the target's size, and, for a policy that reads
its joints, an offset per episode (a calibration error) and noise per step on the joint angles it observes
(the arm itself moves as commanded). The target is placed by the episode's arm, so it stays reachable.

Randomisations are immutable versioned names (`RANDOMISATIONS`), as presets and rigs are: `none` changes
nothing, `robust-v1` is what the `robust-v1` agent preset trains with (`PRESET_RANDOMISATION`). A run records
the name (config.json "train": randomise) and the ranges (config.json "env", checkpoint metadata extra
"randomisation"); a file without them was trained un-randomised (`trained_randomisation`). Evaluation and
deployment never randomise: `reach_stack.policy_files.policy_env_config` builds the nominal env.

Random streams: an episode's values come from its own generator, `episode_rng(seed)`: numpy's PCG64 from
`SeedSequence(seed, spawn_key=(RANDOMISATION_SPAWN_KEY,))`, independent of the env's `np_random`
(`SeedSequence(seed)`, gymnasium's), which places the target. So a randomised run draws the same targets as an
un-randomised one with the same episode seeds, the same seed gives the same values, and every value is drawn
in a fixed order whatever its range (widening one range leaves the others' values as they were). The joint
noise continues the episode's generator step by step. A reset without a seed continues the generator of the
previous episode (reproducible only with seeds, as the targets are).

Link-length cost: a new arm per episode is a pybullet body rebuilt from its URDF, `SimScene.swap_arm`:
15 ms of CPU on the catalogue arms (5 ms URDF text, ~10 ms loadURDF; AMD EPYC, 2 cores shared), against
60-160 ms for `SimScene.rebuild`, which also frames the camera anew from the arm's reach. A randomised reset
costs 21 ms against 2.4 ms nominal; a 75-step episode costs ~130 ms of env steps alone and several seconds
with updates, so every episode gets its own arm: a pool of pre-built bodies or a rebuild every K episodes
would buy under 2 % of training time. pybullet keeps ~30 kB per loaded-and-removed body (~300 MB over
10,000 episodes). Figures and commands: docs/tuning.md, "Domain randomisation".
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from hal.sim.lighting import varied_light
from hal.sim.scene import RGBA, SimScene, turned_camera
from reach_stack.errors import ReachError, unknown
from reach_stack.scene_objects import TargetBodies, TargetLooks
from robots.description import RobotDescription, scaled

Range = tuple[float, float]
RANDOMISATION_SPAWN_KEY = 0x52414E44  # "RAND": the spawn key of the randomisation's stream of an episode seed

# (lo, hi) bounds a range's ends must keep: beyond them the camera loses the arm or the scene is degenerate
_RANGE_BOUNDS: dict[str, Range] = {"link_scale": (0.5, 2.0), "light_scale": (0.1, 2.0), "target_scale": (0.25, 4.0)}
_MAX_SPREAD: dict[str, float] = {"camera_shift_m": 0.25, "camera_turn_deg": 15.0, "light_turn_deg": 90.0,
                                 "colour_shift": 0.5, "joint_offset_rad": 0.2, "joint_noise_rad": 0.1}


@dataclass(frozen=True)
class Randomisation:
    """What varies per episode, as ranges around the nominal setup; the defaults change nothing (`none`).

    Ranges are (lo, hi) factors drawn uniformly; spreads are the most a value moves either way, drawn
    uniformly in [-spread, spread] (the joint noise: a Gaussian standard deviation). Raises ReachError naming
    the field, its value and what is valid.
    """

    link_scale: Range = (1.0, 1.0)  # factor of each DH row's d and a, one draw per row
    camera_shift_m: float = 0.0  # the eye moves by up to this along each world axis [m]
    camera_turn_deg: float = 0.0  # the view turns by up to this in yaw, pitch and roll [deg]
    light_turn_deg: float = 0.0  # the light direction turns by up to this in azimuth and elevation [deg]
    light_scale: Range = (1.0, 1.0)  # factors of the ambient and of the diffuse coefficient (one draw each)
    colour_shift: float = 0.0  # each RGB channel of target, marker, floor and arm moves by up to this (0..1 scale)
    target_scale: Range = (1.0, 1.0)  # factor of the target ball's radius
    joint_offset_rad: float = 0.0  # per episode, added to each observed policy joint [rad]
    joint_noise_rad: float = 0.0  # per step, Gaussian noise (std) on each observed policy joint [rad]

    def __post_init__(self) -> None:
        for name, (low, high) in _RANGE_BOUNDS.items():
            value = getattr(self, name)
            try:
                lo, hi = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ReachError(f"randomisation {name} = {value!r} is invalid: give two numbers (lo, hi)") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and low <= lo <= hi <= high):
                raise ReachError(f"randomisation {name} = ({lo:g}, {hi:g}) is invalid: it must be (lo, hi) with "
                                 f"{low:g} <= lo <= hi <= {high:g} (a factor; (1, 1) leaves it nominal)")
            object.__setattr__(self, name, (lo, hi))
        for name, most in _MAX_SPREAD.items():
            value = getattr(self, name)
            if not isinstance(value, int | float) or not 0.0 <= value <= most:
                raise ReachError(f"randomisation {name} = {value!r} is invalid: it must be a number in "
                                 f"[0, {most:g}] (0 leaves it nominal)")
            object.__setattr__(self, name, float(value))

    @property
    def is_none(self) -> bool:
        """Whether nothing varies (the env then touches nothing and its frames are the nominal ones)."""
        return self == Randomisation()

    @property
    def varies_links(self) -> bool:
        """Whether link lengths vary (the env then needs a DH arm)."""
        return self.link_scale != (1.0, 1.0)

    def draw(self, rng: np.random.Generator, n_links: int, n_observed_joints: int) -> EpisodeDraw:
        """One episode's values from `rng` (`episode_rng`), every value drawn in this fixed order."""
        def spread(most: float, size: int) -> tuple[float, ...]:
            return tuple(float(x) for x in rng.uniform(-most, most, size))

        links = tuple(float(x) for x in rng.uniform(*self.link_scale, n_links))
        shift = spread(self.camera_shift_m, 3)
        turn = spread(math.radians(self.camera_turn_deg), 3)
        light_turn = spread(math.radians(self.light_turn_deg), 2)
        light_factors = tuple(float(x) for x in rng.uniform(*self.light_scale, 2))
        colours = tuple(spread(self.colour_shift, 3) for _ in range(4))
        target = float(rng.uniform(*self.target_scale))
        offsets = spread(self.joint_offset_rad, n_observed_joints)
        return EpisodeDraw(link_scale=links, camera_shift_m=shift, camera_turn_rad=turn, light_turn_rad=light_turn,
                           light_scale=light_factors, target_colour_shift=colours[0], marker_colour_shift=colours[1],
                           floor_colour_shift=colours[2], arm_colour_shift=colours[3], target_scale=target,
                           joint_offset_rad=offsets)

    def to_dict(self) -> dict[str, Any]:
        """Plain form for config.json and checkpoint metadata (ranges as lists)."""
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Randomisation:
        """Rebuild from `to_dict()` (a stored run or checkpoint); raises ReachError for unknown or bad fields."""
        names = {f.name for f in fields(cls)}
        extra = sorted(set(data) - names)
        if extra:
            raise ReachError(f"randomisation has unknown fields {extra}; its fields are {', '.join(sorted(names))}")
        return cls(**{key: tuple(value) if isinstance(value, list) else value for key, value in data.items()})


@dataclass(frozen=True)
class EpisodeDraw:
    """One episode's values (`Randomisation.draw`): factors, shifts [m], turns [rad], colour shifts per RGB
    channel (0..1 scale) and the observed joints' offsets [rad]."""

    link_scale: tuple[float, ...]  # one per DH row
    camera_shift_m: tuple[float, ...]  # x, y, z
    camera_turn_rad: tuple[float, ...]  # yaw, pitch, roll
    light_turn_rad: tuple[float, ...]  # azimuth, elevation
    light_scale: tuple[float, ...]  # ambient, diffuse
    target_colour_shift: tuple[float, ...]  # r, g, b
    marker_colour_shift: tuple[float, ...]
    floor_colour_shift: tuple[float, ...]
    arm_colour_shift: tuple[float, ...]
    target_scale: float
    joint_offset_rad: tuple[float, ...]


NONE = "none"
RANDOMISATIONS: dict[str, Randomisation] = {
    NONE: Randomisation(),
    # the arm's links x0.90-x1.25 each, the camera within 3 cm and 3 deg of its pose, the light within 25 deg
    # and x0.75-x1.25, colours within 0.1 per channel, the target x0.8-x1.2, joint readings offset by up to
    # 0.5 deg per episode and noisy by 0.05 deg per step
    "robust-v1": Randomisation(link_scale=(0.90, 1.25), camera_shift_m=0.03, camera_turn_deg=3.0,
                               light_turn_deg=25.0, light_scale=(0.75, 1.25), colour_shift=0.1,
                               target_scale=(0.8, 1.2), joint_offset_rad=math.radians(0.5),
                               joint_noise_rad=math.radians(0.05)),
}
"""Randomisations by versioned name (a name never changes meaning; new values get the next version)."""

PRESET_RANDOMISATION: dict[str, str] = {"robust-v1": "robust-v1"}
"""The randomisation a run of an agent preset version trains with when `--randomise` does not say (any
preset not listed: none)."""


def get_randomisation(name: str) -> Randomisation:
    """The randomisation `name`. Raises UnknownNameError listing the valid names."""
    try:
        return RANDOMISATIONS[name]
    except KeyError:
        raise unknown("randomisation", name, list(RANDOMISATIONS)) from None


def preset_randomisation(preset: str) -> str:
    """The randomisation name a run of versioned preset `preset` trains with by default."""
    return PRESET_RANDOMISATION.get(preset, NONE)


def trained_randomisation(extra: Mapping[str, Any]) -> Randomisation:
    """The randomisation a checkpoint's metadata `extra` says its policy trained with (none for a file without
    it). Raises ReachError for a stored one this version cannot read."""
    stored = extra.get("randomisation")
    if stored is None:
        return Randomisation()
    return Randomisation.from_dict({k: v for k, v in stored.items() if k != "name"})


def randomisation_record(name: str, randomisation: Randomisation) -> dict[str, Any]:
    """What a checkpoint stores (metadata extra "randomisation"): the name and its ranges."""
    return {"name": name, **randomisation.to_dict()}


def episode_rng(seed: int) -> np.random.Generator:
    """The generator of episode `seed`'s randomisation (module docstring: independent of the target's)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(RANDOMISATION_SPAWN_KEY,))))


def _shifted(rgba: RGBA, shift: tuple[float, ...]) -> RGBA:
    r, g, b = (min(1.0, max(0.0, c + s)) for c, s in zip(rgba[:3], shift, strict=True))
    return r, g, b, rgba[3]


class SceneRandomiser:
    """Puts episode draws into `scene` and its task `bodies`, around the setup they have when it is made:
    the camera's pose, the light, the colours, the target looks and the arm `arm` (the run's; link factors
    multiply its lengths).

    Raises ReachError when link lengths vary and `arm` has no DH rows (a user's URDF arm).
    """

    def __init__(self, scene: SimScene, bodies: TargetBodies, arm: RobotDescription,
                 randomisation: Randomisation) -> None:
        if randomisation.varies_links and arm.dh is None:
            raise ReachError(f"robot '{arm.name}' comes from a URDF: link-length randomisation needs a DH robot; "
                             "use a randomisation with link_scale (1, 1)")
        self._scene, self._bodies, self._arm = scene, bodies, arm
        self._camera = scene.camera  # the pose as framed (eye and look-at given)
        self._light = scene.config.light
        self._floor = scene.config.floor_rgba
        self._robot = scene.config.robot_rgba
        self._looks: TargetLooks = bodies.looks

    def apply(self, draw: EpisodeDraw) -> RobotDescription:
        """Set the scene to `draw`; returns the episode's arm (the run's arm with its links scaled)."""
        arm = self._arm
        if any(f != 1.0 for f in draw.link_scale):
            arm = scaled(self._arm, draw.link_scale)
        if arm != self._scene.description:
            self._scene.swap_arm(arm)
        self._scene.set_camera(turned_camera(self._camera, draw.camera_shift_m, draw.camera_turn_rad))
        self._scene.set_light(varied_light(self._light, *draw.light_turn_rad, *draw.light_scale))
        self._scene.set_floor_color(_shifted(self._floor, draw.floor_colour_shift))
        if self._robot is not None:
            self._scene.set_robot_color(_shifted(self._robot, draw.arm_colour_shift))
        looks = self._looks
        self._bodies.restyle(replace(
            looks, radius_m=looks.radius_m * draw.target_scale, rgba=_shifted(looks.rgba, draw.target_colour_shift),
            marker_rgba=None if looks.marker_rgba is None else _shifted(looks.marker_rgba, draw.marker_colour_shift)))
        return arm
