"""Where the targets go each episode, by mode name.

All modes place targets at end-effector positions of the arm itself, so every target is
reachable: `fixed` (the paper's: one fixed pose), `random` (continuous joint offsets from
home, sampled each episode), `lattice` (random, but on the 5 deg lattice around home so
the paper's action set can reach it exactly). A held-out region of the workspace: `random-outside-region`
trains on random targets outside it, `region` tests on targets inside it (`TargetConfig.region_deg`, a wedge
of the first policy joint's offsets), so an evaluation can ask whether the policy generalises to a part of
the workspace it never saw.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from reach_stack.errors import ReachError, unknown
from robots.description import RobotDescription, nominal
from robots.workspace import ee_positions

LATTICE_STEP_DEG = 5.0


@dataclass(frozen=True)
class TargetConfig:
    """Target region, as joint offsets of the policy joints from the home pose [deg]."""

    fixed_offset_deg: tuple[float, ...] = (20.0, -15.0, 15.0)
    span_deg: tuple[float, ...] = (40.0, 25.0, 25.0)
    region_deg: tuple[float, float] = (20.0, 40.0)  # the held-out wedge: first policy joint's offset [lo, hi]

    def __post_init__(self) -> None:
        lo, hi = self.region_deg
        span = self.span_deg[0]
        if not -span <= lo < hi <= span or (lo == -span and hi == span):
            raise ReachError(f"region_deg {self.region_deg} must be a proper sub-interval [lo, hi] of the first "
                             f"policy joint's span [-{span}, {span}] deg")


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


def outside_region_target(desc: RobotDescription, cfg: TargetConfig, rng: np.random.Generator) -> np.ndarray:
    """A `random` target whose first policy joint's offset lies outside `region_deg` (uniform over the rest)."""
    span = np.asarray(cfg.span_deg)
    offsets = rng.uniform(-span, span)
    lo, hi = cfg.region_deg
    below, above = lo + span[0], span[0] - hi  # widths of the two allowed intervals
    u = rng.uniform(0.0, below + above)
    offsets[0] = -span[0] + u if u < below else hi + (u - below)
    return ee_positions(desc, _joints_from_offsets(desc, offsets[None]))[0]


def region_target(desc: RobotDescription, cfg: TargetConfig, rng: np.random.Generator) -> np.ndarray:
    """A `random` target whose first policy joint's offset lies inside `region_deg` (the held-out wedge)."""
    span = np.asarray(cfg.span_deg)
    offsets = rng.uniform(-span, span)
    offsets[0] = rng.uniform(*cfg.region_deg)
    return ee_positions(desc, _joints_from_offsets(desc, offsets[None]))[0]


TARGET_MODES: dict[str, TargetSampler] = {
    "fixed": fixed_target,
    "random": random_target,
    "lattice": lattice_target,
    "random-outside-region": outside_region_target,
    "region": region_target,
}


def get_target_sampler(name: str) -> TargetSampler:
    """The sampler of target mode `name`; raises UnknownNameError listing the valid ones."""
    try:
        return TARGET_MODES[name]
    except KeyError:
        raise unknown("target mode", name, list(TARGET_MODES)) from None
