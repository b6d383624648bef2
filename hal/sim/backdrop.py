"""The floor as a backdrop: rendered once per camera, light and colour instead of in every frame.

TinyRenderer's time goes into filling pixels, and the floor fills most of an 84x84 frame: drawing it
costs about half of a frame (0.85 of 1.65 ms on this machine). Nothing casts shadows on it (the scene
renders without shadows), so its pixels depend only on the camera, the light and its colour. A
`FloorBackdrop` renders the floor alone, in a pybullet client of its own, and keeps its colour and
depth images; the scene renders the other bodies and keeps their pixels where they are nearer than
the floor. That is the depth test the renderer would have done, done once: the frames are the same
to the last bit (tests/test_hal_backdrop.py compares them with frames that draw the floor).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hal.errors import HalError
from hal.sim.lighting import LightConfig
from hal.sim.quiet import connect_direct, disconnect, p

RGBA = tuple[float, float, float, float]


def camera_image(client: int, width_px: int, height_px: int, view: Sequence[float],
                 projection: Sequence[float], light: LightConfig) -> tuple[np.ndarray, np.ndarray]:
    """One TinyRenderer image of `client`'s bodies: (H x W x 3 uint8 RGB, H x W float32 depth in the
    renderer's [0, 1] buffer units, 1 where nothing was drawn). No shadow, no segmentation mask.
    """
    _, _, rgba, depth, _ = p.getCameraImage(
        width_px, height_px, list(view), list(projection), lightDirection=list(light.direction),
        lightColor=list(light.color), lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse,
        lightSpecularCoeff=light.specular, shadow=0, renderer=p.ER_TINY_RENDERER,
        flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=client,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height_px, width_px, 4)[:, :, :3]
    return rgb, np.asarray(depth, dtype=np.float32).reshape(height_px, width_px)


class FloorBackdrop:
    """The floor box alone in its own DIRECT client, and its images per camera and light.

    half_extent_m: half the floor's side (m); the box's top face lies at z = 0, as the scene's floor.
    Raises HalError when pybullet cannot start a client.
    """

    def __init__(self, half_extent_m: float, rgba: RGBA) -> None:
        self._client = connect_direct()
        if self._client < 0:
            raise HalError("pybullet could not start a DIRECT client for the floor backdrop")
        extents = [half_extent_m, half_extent_m, 0.01]
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=extents, rgbaColor=list(rgba),
                                  physicsClientId=self._client)
        self._floor = p.createMultiBody(0, -1, vis, basePosition=[0, 0, -0.01], physicsClientId=self._client)
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def set_color(self, rgba: RGBA) -> None:
        """Recolour the floor (its cached images are dropped)."""
        p.changeVisualShape(self._floor, -1, rgbaColor=list(rgba), physicsClientId=self._client)
        self._cache.clear()

    def composite(self, rgb: np.ndarray, depth: np.ndarray, view: Sequence[float], projection: Sequence[float],
                  light: LightConfig) -> np.ndarray:
        """The frame `rgb` (H x W x 3, with its `depth`) of the other bodies with the floor behind them:
        a new H x W x 3 uint8 array. A pixel at exactly the floor's depth shows the floor."""
        floor_rgb, floor_depth = self._layer(rgb.shape[1], rgb.shape[0], view, projection, light)
        return np.where((depth < floor_depth)[:, :, None], rgb, floor_rgb)

    def _layer(self, width_px: int, height_px: int, view: Sequence[float], projection: Sequence[float],
               light: LightConfig) -> tuple[np.ndarray, np.ndarray]:
        key = (width_px, height_px, tuple(view), tuple(projection), tuple(light.direction), tuple(light.color),
               light.ambient, light.diffuse, light.specular)
        layer = self._cache.get(key)
        if layer is None:
            if len(self._cache) >= 8:  # a jittered camera makes a new key per episode: keep a few
                self._cache.clear()
            rgb, depth = camera_image(self._client, width_px, height_px, view, projection, light)
            layer = self._cache[key] = (rgb.copy(), depth)
        return layer

    def close(self) -> None:
        """Disconnect the backdrop's client (idempotent)."""
        if self._client >= 0:
            disconnect(self._client)
            self._client = -1
