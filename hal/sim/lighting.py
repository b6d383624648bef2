"""The simulated camera's light: what the scene and its floor backdrop both render with."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class LightConfig:
    """TinyRenderer light: direction (towards the light), colour and Phong coefficients."""

    direction: Vec3 = (0.6, -0.8, 1.5)
    color: Vec3 = (1.0, 1.0, 1.0)
    ambient: float = 0.55
    diffuse: float = 0.55
    specular: float = 0.05


def varied_light(light: LightConfig, azimuth_rad: float, elevation_rad: float, ambient_factor: float,
                 diffuse_factor: float) -> LightConfig:
    """`light` with its direction turned by `azimuth_rad` about the world z axis and by `elevation_rad` up
    (positive) or down in its vertical plane (kept within 5 deg of the horizon and of the zenith), and its
    ambient and diffuse coefficients multiplied by the factors (a domain-randomised light)."""
    x, y, z = light.direction
    horizontal, length = math.hypot(x, y), math.sqrt(x * x + y * y + z * z)
    azimuth = math.atan2(y, x) + azimuth_rad
    limit = math.radians(85.0)
    elevation = min(limit, max(math.radians(5.0), math.atan2(z, horizontal) + elevation_rad))
    direction = (length * math.cos(elevation) * math.cos(azimuth), length * math.cos(elevation) * math.sin(azimuth),
                 length * math.sin(elevation))
    return replace(light, direction=direction, ambient=light.ambient * ambient_factor,
                   diffuse=light.diffuse * diffuse_factor)
