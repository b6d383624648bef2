"""Where the targets go each episode, by mode name.

All modes place targets at end-effector positions of the arm itself, so every target is
reachable: `fixed` (the paper's: one fixed pose), `random` (continuous joint offsets from
home, sampled each episode), `lattice` (random, but on the 5 deg lattice around home so
the paper's action set can reach it exactly).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from reach_stack.errors import unknown
from robots.description import RobotDescription, nominal
from robots.workspace import ee_positions

LATTICE_STEP_DEG = 5.0


@dataclass(frozen=True)
class TargetConfig:
    """Target region, as joint offsets of the policy joints from the home pose [deg]."""

    fixed_offset_deg: tuple[float, ...] = (20.0, -15.0, 15.0)
    span_deg: tuple[float, ...] = (40.0, 25.0, 25.0)


def _joints_from_offsets(desc: RobotDescription, offsets_deg: np.ndarray) -> np.ndarray:
    q = np.tile(desc.home, (offsets_deg.shape[0], 1))
    q[:, list(desc.policy_joints)] += np.deg2rad(offsets_deg)
    return np.clip(q, desc.lower, desc.upper)


TargetSampler = Callable[[RobotDescription, TargetConfig, np.random.Generator], np.ndarray]


def fixed_target(desc: RobotDescription, cfg: TargetConfig, rng: np.random.Generator) -> np.ndarray:
    """The one fixed target: the NOMINAL arm at home plus `fixed_offset_deg` (multiples of 5 deg).

    A fixed point in space: an arm with scaled links (the sensitivity study) sees the same target,
    which the nominal arm reaches exactly on the 5-degree lattice.
    """
    model = nominal(desc)
    return ee_positions(model, _joints_from_offsets(model, np.asarray([cfg.fixed_offset_deg])))[0]


def random_target(desc: RobotDescription, cfg: TargetConfig, rng: np.random.Generator) -> np.ndarray:
    """A continuous target: home plus uniform offsets within +-span_deg."""
    span = np.asarray(cfg.span_deg)
    return ee_positions(desc, _joints_from_offsets(desc, rng.uniform(-span, span)[None]))[0]


def lattice_target(desc: RobotDescription, cfg: TargetConfig, rng: np.random.Generator) -> np.ndarray:
    """A target on the 5 deg lattice around home, within +-span_deg."""
    steps = np.floor(np.asarray(cfg.span_deg) / LATTICE_STEP_DEG).astype(int)
    k = rng.integers(-steps, steps + 1)
    return ee_positions(desc, _joints_from_offsets(desc, (k * LATTICE_STEP_DEG)[None].astype(float)))[0]


TARGET_MODES: dict[str, TargetSampler] = {
    "fixed": fixed_target,
    "random": random_target,
    "lattice": lattice_target,
}


def get_target_sampler(name: str) -> TargetSampler:
    """The sampler of target mode `name`; raises UnknownNameError listing the valid ones."""
    try:
        return TARGET_MODES[name]
    except KeyError:
        raise unknown("target mode", name, list(TARGET_MODES)) from None
