"""The simulated camera's light: what the scene and its floor backdrop both render with."""

from __future__ import annotations

from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class LightConfig:
    """TinyRenderer light: direction (towards the light), colour and Phong coefficients."""

    direction: Vec3 = (0.6, -0.8, 1.5)
    color: Vec3 = (1.0, 1.0, 1.0)
    ambient: float = 0.55
    diffuse: float = 0.55
    specular: float = 0.05
