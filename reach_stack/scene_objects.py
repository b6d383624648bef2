"""The reaching task's bodies in a simulated scene: target balls, their floor "shadows" and the tool marker.

hal.sim draws generic visual-only shapes; this module gives them their meaning in the task. The bodies are
added in the order the catalogue policies were trained with (targets, marker, shadows), so the frames stay
those of training. Lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hal.sim.scene import RGBA, SimScene
from reach_stack.errors import ReachError

SHADOW_THICKNESS_M = 0.002
SHADOW_HEIGHT_M = 0.001  # the disc's centre: just above the floor's top face (z = 0)


@dataclass(frozen=True)
class TargetLooks:
    """How the task's bodies look. `shadow_rgba` None: no shadow; `marker_rgba` None: no tool marker.

    The shadow is a dark disc on the floor under each target: one view of a floating ball is ambiguous
    along the camera ray; its shadow fixes the ground position, the gap the height. The marker is a ball
    at the tool point, so the camera shows where the end effector is; smaller than the target, it
    disappears inside the target ball when the tool is within 3 cm of its centre.
    """

    n_targets: int = 1
    radius_m: float = 0.08
    rgba: RGBA = (1.0, 0.95, 0.2, 1.0)
    shadow_rgba: RGBA | None = (0.12, 0.12, 0.12, 1.0)
    marker_radius_m: float = 0.05
    marker_rgba: RGBA | None = (0.1, 0.9, 0.3, 1.0)


RIGS: dict[str, TargetLooks] = {
    # the looks the catalogue policies were trained with: the tool marker vanishes inside the target ball
    # within 3 cm of its centre, so the last centimetres of a reach are invisible in the pixels
    "classic-v1": TargetLooks(),
    # a smaller target and a dark tool marker: the marker stays visible (as a dark crescent on the bright
    # ball, or the ball's edge beside it) down to 1 cm from the centre, inside the 2 cm success threshold
    "marker-v1": TargetLooks(radius_m=0.04, marker_radius_m=0.03, marker_rgba=(0.05, 0.05, 0.55, 1.0)),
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
    """The target balls, their shadows and the tool marker, added to `scene` (one set per scene)."""

    def __init__(self, scene: SimScene, looks: TargetLooks | None = None) -> None:
        self.looks = looks or TargetLooks()
        if self.looks.n_targets < 1:
            raise ReachError(f"a reaching scene needs at least one target, got n_targets={self.looks.n_targets}")
        self._scene = scene
        self._targets = [scene.add_visual_sphere(self.looks.radius_m, self.looks.rgba)
                         for _ in range(self.looks.n_targets)]
        self._marker: int | None = None
        if self.looks.marker_rgba is not None:
            self._marker = scene.add_visual_sphere(self.looks.marker_radius_m, self.looks.marker_rgba)
            scene.follow_ee(self._marker)
        self.shadows = self._make_shadows(self.looks)
        self._positions = np.zeros((self.looks.n_targets, 3))

    def _make_shadows(self, looks: TargetLooks) -> list[int]:
        shadow = looks.shadow_rgba
        return ([self._scene.add_visual_disc(looks.radius_m, SHADOW_THICKNESS_M, shadow)
                 for _ in range(looks.n_targets)] if shadow is not None else [])

    def restyle(self, looks: TargetLooks) -> None:
        """Give the bodies `looks` in place (a domain-randomised episode): colours are changed; another target
        radius re-creates the target balls and their shadows (a visual shape has a fixed size, ~1 ms each),
        placed where the old ones were.

        Raises ReachError for looks with another number of targets, marker size, or with a marker or shadows
        where these have none (or none where these have them).
        """
        old = self.looks
        if (looks.n_targets != old.n_targets or looks.marker_radius_m != old.marker_radius_m
                or (looks.marker_rgba is None) != (old.marker_rgba is None)
                or (looks.shadow_rgba is None) != (old.shadow_rgba is None)):
            raise ReachError("restyle changes colours and the target radius only: the looks must keep the number "
                             f"of targets ({old.n_targets}), the marker size and whether marker and shadows exist")
        if looks.radius_m != old.radius_m:
            for body in (*self._targets, *self.shadows):
                self._scene.remove_body(body)
            self._targets = [self._scene.add_visual_sphere(looks.radius_m, looks.rgba)
                             for _ in range(looks.n_targets)]
            self.shadows = self._make_shadows(looks)
            self.place(self._positions)
        self.looks = looks
        self.set_color(looks.rgba)
        if self._marker is not None and looks.marker_rgba is not None:
            self._scene.set_body_color(self._marker, looks.marker_rgba)
        if looks.shadow_rgba is not None:
            for body in self.shadows:
                self._scene.set_body_color(body, looks.shadow_rgba)

    def place(self, positions_m: np.ndarray) -> None:
        """Put the target centres at `positions_m` [m], shape (n_targets, 3), their shadows on the floor below.

        Raises ReachError for another number of positions.
        """
        positions = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        if positions.shape[0] != len(self._targets):
            raise ReachError(f"the scene has {len(self._targets)} targets, got {positions.shape[0]} positions")
        for body, pos in zip(self._targets, positions, strict=True):
            self._scene.set_body_pose(body, pos)
        for body, pos in zip(self.shadows, positions if self.shadows else [], strict=True):
            self._scene.set_body_pose(body, np.array([pos[0], pos[1], SHADOW_HEIGHT_M]))
        self._positions = positions.copy()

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
