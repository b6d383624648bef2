"""The reaching task's bodies in a simulated scene: target balls, their floor "shadows" or stands, the tool marker.

hal.sim draws generic visual-only shapes; this module gives them their meaning in the task. The bodies are
added in the order the classic-v1 policies were trained with (targets, marker, shadows), stands last, so the
frames of the rigs without stands stay those of training. What a user builds for each rig: docs/rig.md.
Lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hal.sim.scene import RGBA, SimScene
from reach_stack.errors import ReachError

SHADOW_THICKNESS_M = 0.002
SHADOW_HEIGHT_M = 0.001  # the disc's centre: just above the floor's top face (z = 0)
# a visual shape has a fixed size, so a stand is one post this long, its top under the ball, sunk through the
# floor: the scene draws nothing below the floor's top face (z = 0) from a camera above it (the floor is
# opaque, and hal.sim's backdrop keeps only what is nearer than the floor)
STAND_LENGTH_M = 4.0


@dataclass(frozen=True)
class TargetLooks:
    """How the task's bodies look. `shadow_rgba` None: no shadow; `marker_rgba` None: no tool marker;
    `stand_rgba` None: no stand.

    One view of a floating ball is ambiguous along the camera ray; something under it fixes its ground
    position. The shadow is a dark disc on the floor under each target (no real setup has one); the stand is
    a vertical post of radius `stand_radius_m` from the floor to the ball's bottom, a rod a user can build.
    The marker is a ball at the tool point, so the camera shows where the end effector is; smaller than the
    target, it disappears inside the target ball when the tool is within radius_m - marker_radius_m of the
    target's centre.
    """

    n_targets: int = 1
    radius_m: float = 0.08
    rgba: RGBA = (1.0, 0.95, 0.2, 1.0)
    shadow_rgba: RGBA | None = (0.12, 0.12, 0.12, 1.0)
    marker_radius_m: float = 0.05
    marker_rgba: RGBA | None = (0.1, 0.9, 0.3, 1.0)
    stand_rgba: RGBA | None = None
    stand_radius_m: float = 0.01


RIGS: dict[str, TargetLooks] = {
    # Visibility figures: `reach-stack bench rig --rig NAME` (24 poses per robot, seed 1900; the share of cases
    # in which the body shows at least one pixel of the 84x84 policy frame, puma560 / rv6sl).
    # The looks of the oracle-protocol policies (docs/results/oracle-policies.md). The tool marker vanishes
    # inside the target ball within 3 cm of its centre: at 3 cm it shows in 17 / 29 %, at 2 and 1 cm in 0 %, so
    # the last centimetres of a reach are invisible in the pixels. The shadow disc exists in no real setup.
    "classic-v1": TargetLooks(),
    # A smaller target and a dark tool marker. On rv6sl (tool point on the flange) the marker shows in 83 % at
    # 2 cm and 21 % at 1 cm; on puma560 (tool point at the wrist centre, inside joint housings of 4.6 cm
    # radius) it never shows, and the wrist covers the target: it shows in 58 % at 2 cm, 50 % at 1 cm.
    "marker-v1": TargetLooks(radius_m=0.04, marker_radius_m=0.03, marker_rgba=(0.05, 0.05, 0.55, 1.0)),
    # A rig a user can build (docs/rig.md): the ball (100 mm, yellow) on a white post of 20 mm diameter from
    # the floor to its bottom in place of the shadow, and a dark blue tool marker as large as the ball. A
    # marker smaller than the ball vanishes inside it within the difference of their radii, and one under
    # 5 cm stays inside puma560's wrist (a 4.5 cm one shows in 50 % at 10 cm, 12 poses); of equal size, neither hides
    # inside the other, and which of the two is in front tells the depth offset. At 10 / 5 / 3 / 2 / 1 cm the
    # marker shows in 100 / 100 / 92 / 100 / 96 % (puma560; median 11 / 9.5 / 7.5 / 8.5 / 6 px) and
    # 100 / 100 / 96 / 100 / 100 % (rv6sl; median 26 / 25 / 17 / 24 / 16.5 px) at 84x84, in 100 % at every
    # distance at 640x480 (puma560 median 349 / 326 / 238 / 277 / 219 px); the target in 92-100 % at every
    # distance. A post of 1 cm radius shows in a median 97 / 94 % of the image rows from the ball to its foot
    # at 84x84 (about 1.5 cm a pixel there); one of 0.75 cm in 78 / 88 %, 0.5 cm in 51 / 58 % (12 poses): thinner posts
    # break up into dots. Post and marker are outside the localiser's hue band around the ball's yellow
    # (white: no hue; blue: 240 deg against 56 deg).
    "stand-v1": TargetLooks(radius_m=0.05, shadow_rgba=None, marker_radius_m=0.05, marker_rgba=(0.05, 0.05, 0.55, 1.0),
                            stand_rgba=(0.9, 0.9, 0.9, 1.0), stand_radius_m=0.01),
}
"""How the task's bodies look, by versioned name (a name never changes meaning). A policy learns the looks
it was trained with: its file records the rig name, and eval and deploy draw that rig."""
DEFAULT_RIG = "classic-v1"


def rig_looks(name: str) -> TargetLooks:
    """The looks of rig `name`. Raises UnknownNameError listing the valid names."""
    from reach_stack.errors import unknown

    try:
        return RIGS[name]
    except KeyError:
        raise unknown("rig", name, sorted(RIGS)) from None


class TargetBodies:
    """The target balls, their shadows or stands and the tool marker, added to `scene` (one set per scene)."""

    def __init__(self, scene: SimScene, looks: TargetLooks | None = None) -> None:
        self.looks = looks or TargetLooks()
        if self.looks.n_targets < 1:
            raise ReachError(f"a reaching scene needs at least one target, got n_targets={self.looks.n_targets}")
        self._scene = scene
        self._targets = [scene.add_visual_sphere(self.looks.radius_m, self.looks.rgba)
                         for _ in range(self.looks.n_targets)]
        self.marker: int | None = None
        if self.looks.marker_rgba is not None:
            self.marker = scene.add_visual_sphere(self.looks.marker_radius_m, self.looks.marker_rgba)
            scene.follow_ee(self.marker)
        self.shadows = self._make_shadows(self.looks)
        stand = self.looks.stand_rgba
        self.stands = ([scene.add_visual_disc(self.looks.stand_radius_m, STAND_LENGTH_M, stand)
                        for _ in range(self.looks.n_targets)] if stand is not None else [])
        self._positions = np.zeros((self.looks.n_targets, 3))

    def _make_shadows(self, looks: TargetLooks) -> list[int]:
        shadow = looks.shadow_rgba
        return ([self._scene.add_visual_disc(looks.radius_m, SHADOW_THICKNESS_M, shadow)
                 for _ in range(looks.n_targets)] if shadow is not None else [])

    def restyle(self, looks: TargetLooks) -> None:
        """Give the bodies `looks` in place (a domain-randomised episode): colours are changed; another target
        radius re-creates the target balls and their shadows (a visual shape has a fixed size, ~1 ms each),
        placed where the old ones were, and puts the stands' tops under the new balls.

        Raises ReachError for looks with another number of targets, marker or stand size, or with a marker,
        shadows or stands where these have none (or none where these have them).
        """
        old = self.looks
        if (looks.n_targets != old.n_targets or looks.marker_radius_m != old.marker_radius_m
                or looks.stand_radius_m != old.stand_radius_m
                or (looks.marker_rgba is None) != (old.marker_rgba is None)
                or (looks.shadow_rgba is None) != (old.shadow_rgba is None)
                or (looks.stand_rgba is None) != (old.stand_rgba is None)):
            raise ReachError("restyle changes colours and the target radius only: the looks must keep the number "
                             f"of targets ({old.n_targets}), the marker and stand sizes and whether marker, "
                             "shadows and stands exist")
        self.looks = looks  # before `place`: the stands go under balls of the new radius
        if looks.radius_m != old.radius_m:
            for body in (*self._targets, *self.shadows):
                self._scene.remove_body(body)
            self._targets = [self._scene.add_visual_sphere(looks.radius_m, looks.rgba)
                             for _ in range(looks.n_targets)]
            self.shadows = self._make_shadows(looks)
            self.place(self._positions)
        self.set_color(looks.rgba)
        if self.marker is not None and looks.marker_rgba is not None:
            self._scene.set_body_color(self.marker, looks.marker_rgba)
        if looks.shadow_rgba is not None:
            for body in self.shadows:
                self._scene.set_body_color(body, looks.shadow_rgba)
        if looks.stand_rgba is not None:
            for body in self.stands:
                self._scene.set_body_color(body, looks.stand_rgba)

    def place(self, positions_m: np.ndarray) -> None:
        """Put the target centres at `positions_m` [m], shape (n_targets, 3), their shadows on the floor below,
        their stands' tops at the balls' bottoms.

        Raises ReachError for another number of positions, or a ball whose bottom lies higher above the floor
        than a stand is long (STAND_LENGTH_M).
        """
        positions = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        if positions.shape[0] != len(self._targets):
            raise ReachError(f"the scene has {len(self._targets)} targets, got {positions.shape[0]} positions")
        if self.stands and np.any(positions[:, 2] - self.looks.radius_m > STAND_LENGTH_M):
            raise ReachError(f"a target at height {positions[:, 2].max():.3f} m is out of its stand's reach: the "
                             f"rig's stand is a {STAND_LENGTH_M:g} m post from the floor; place targets lower")
        for body, pos in zip(self._targets, positions, strict=True):
            self._scene.set_body_pose(body, pos)
        for body, pos in zip(self.shadows, positions if self.shadows else [], strict=True):
            self._scene.set_body_pose(body, np.array([pos[0], pos[1], SHADOW_HEIGHT_M]))
        top_below_ball = self.looks.radius_m + STAND_LENGTH_M / 2.0
        for body, pos in zip(self.stands, positions if self.stands else [], strict=True):
            self._scene.set_body_pose(body, np.array([pos[0], pos[1], pos[2] - top_below_ball]))
        self._positions = positions.copy()

    @property
    def targets(self) -> list[int]:
        """The target balls' body ids in the scene."""
        return list(self._targets)

    @property
    def positions_m(self) -> np.ndarray:
        """Target centres [m], shape (n_targets, 3)."""
        return self._positions.copy()

    def distance_to_closest_m(self, point_m: np.ndarray) -> float:
        """Euclidean distance from `point_m` [m] to the closest target centre [m]."""
        return float(np.min(np.linalg.norm(self._positions - np.asarray(point_m, dtype=float), axis=1)))

    def set_color(self, rgba: RGBA) -> None:
        """Colour every target ball."""
        for body in self._targets:
            self._scene.set_body_color(body, rgba)
