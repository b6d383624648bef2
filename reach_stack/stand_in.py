"""A stand-in for a real arm in its own process, and the one thing a real arm lacks: its truth, for scoring.

`reach-stack mock-arm --camera-port PORT` runs mock drives on a bus another process reaches (udp_multicast,
socketcan) and serves the plant's camera as an MJPEG stream (hal.camera_stream.MjpegServer). `StandInScene`
is what that stream shows: the plant posed at the drives' actual joint positions, with the task's bodies (the
target ball where the user placed it, its shadow or stand, the tool marker) in the looks of a rig (the ball's
outline of the rig's radius, as a real ball's: `physical_looks`), rendered at the plant camera's resolution
(the policy camera's) or at a size of its own (a real camera's 640x480: the same camera, pose and vertical
field of view, its image wider at 4:3). It also knows the truth: where the tool
really is and how far from the target, served as JSON at `TRUTH_PATH` when asked (`--serve-truth`).

`StandInTruth(url)` reads that JSON on the deploying side, only where the user asks for it
(`deploy --score-truth URL`): the stand-in's simulator truth, for scoring; a real arm has none, and the
episodes themselves never see it. Lengths in metres.
"""

from __future__ import annotations

import contextlib
import json
import threading
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from calibration.sim_capture import TINY_RENDERER_SPHERE_SILHOUETTE
from hal.sim.scene import SceneConfig, SimScene
from reach_stack.errors import ReachError
from reach_stack.scene_objects import TargetBodies, TargetLooks
from robots.description import RobotDescription

TRUTH_PATH = "/truth"
TARGET_MISMATCH_M = 1e-3
"""The deploying side's target and the stand-in's may differ this much [m] (rounding of the command line)."""


@dataclass(frozen=True)
class TruthReading:
    """The stand-in's simulator truth: the tool position, the target placed in its scene (None: none placed) and
    their distance [m] (None without a target)."""

    tool_m: np.ndarray
    target_m: np.ndarray | None
    distance_m: float | None

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (lists of floats, None kept)."""
        return {"tool_m": self.tool_m.tolist(),
                "target_m": None if self.target_m is None else self.target_m.tolist(),
                "distance_m": self.distance_m}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TruthReading:
        """The reading a `to_json` dict holds. Raises ReachError naming a missing or malformed field."""
        try:
            tool = np.asarray(data["tool_m"], dtype=float).reshape(3)
            target = None if data["target_m"] is None else np.asarray(data["target_m"], dtype=float).reshape(3)
            distance = None if data["distance_m"] is None else float(data["distance_m"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ReachError(f"the stand-in's truth is not a truth reading ({type(exc).__name__}: {exc}); expected "
                             "tool_m, target_m and distance_m (reach-stack mock-arm --serve-truth)") from None
        return cls(tool, target, distance)


def physical_looks(looks: TargetLooks) -> TargetLooks:
    """`looks` with the target ball drawn so that its outline has the rig's radius, as a real ball's does:
    TinyRenderer draws a sphere as a polyhedron whose outline is TINY_RENDERER_SPHERE_SILHOUETTE of its radius,
    and a deploying side that takes the stand-in for a real arm localises the ball by its outline."""
    return replace(looks, radius_m=looks.radius_m / TINY_RENDERER_SPHERE_SILHOUETTE)


RENDER_START_TIMEOUT_S = 60.0
"""How long the render process may take to come up (imports, its own scene) [s]."""


class StandInScene:
    """The stand-in's plant posed at `joint_positions()` [rad], with the task's bodies in `looks`.

    target_m: where the target ball is drawn (None: no target, no task bodies). size_px: (width, height) of the
    rendered frames [px] (None: the plant camera's own). Frames are rendered by a process of its own holding a
    copy of the plant (`_render_loop`): pybullet holds the GIL through a whole render (about 35 ms at 640x480 on
    this project's machine), which in the drives' process stalls their threads past the deploying side's
    following window. `plant` stays here for the truth. `render()` and `truth()` may be called from any thread;
    `close()` ends the render process. Raises ReachError when the render process does not come up.
    """

    def __init__(self, plant: SimScene, joint_positions: Callable[[], np.ndarray], looks: TargetLooks,
                 target_m: np.ndarray | None, size_px: tuple[int, int] | None = None) -> None:
        import multiprocessing

        self.plant = plant
        self.size_px = size_px
        self._joint_positions = joint_positions
        self._lock = threading.Lock()
        self.target_m = None if target_m is None else np.asarray(target_m, dtype=float).reshape(3).copy()
        context = multiprocessing.get_context("spawn")
        self._conn, child = context.Pipe()
        # the plant's camera with its pose as the plant resolved it: the render process's scene takes it as given
        # and does not frame the arm from its reach anew (scipy's optimiser: about a second of its start-up)
        config = replace(plant.config, camera=plant.camera)
        self._process = context.Process(target=_render_loop, name="stand-in-camera", daemon=True,
                                        args=(child, plant.description, config, physical_looks(looks),
                                              self.target_m, size_px))
        self._process.start()
        child.close()
        if not self._conn.poll(RENDER_START_TIMEOUT_S) or self._conn.recv() != _READY:
            self.close()
            raise ReachError(f"the stand-in's camera (its render process) did not come up within "
                             f"{RENDER_START_TIMEOUT_S:g} s")

    def render(self) -> np.ndarray:
        """The plant camera's frame of the arm where its drives are, H x W x 3 uint8 RGB (`size_px`). Raises
        ReachError when the render process is gone."""
        q = np.asarray(self._joint_positions(), dtype=float)
        with self._lock:
            try:
                self._conn.send(q)
                return self._conn.recv()
            except (EOFError, OSError) as exc:
                raise ReachError(f"the stand-in's render process is gone ({exc})") from None

    def truth(self) -> TruthReading:
        """Where the tool is now [m], the target and their distance [m]."""
        q = self._joint_positions()
        with self._lock:
            self.plant.set_joint_positions(q)
            tool = np.asarray(self.plant.ee_position(), dtype=float).copy()
        distance = None if self.target_m is None else float(np.linalg.norm(tool - self.target_m))
        return TruthReading(tool, self.target_m, distance)

    def close(self) -> None:
        """End the render process (idempotent)."""
        with self._lock:
            if self._process.is_alive():
                with contextlib.suppress(OSError):
                    self._conn.send(None)
                self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(timeout=5.0)
            self._conn.close()

    def __enter__(self) -> StandInScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_READY = "ready"


def _render_loop(conn: Connection, description: RobotDescription, config: SceneConfig, looks: TargetLooks,
                 target_m: np.ndarray | None, size_px: tuple[int, int] | None) -> None:
    """The render process: its own scene of the plant with the task's bodies; for each joint pose [rad] received,
    the frame back; None (or a closed pipe) ends it."""
    scene = SimScene(description, config)
    try:
        if target_m is not None:
            TargetBodies(scene, looks).place(target_m[None])
        conn.send(_READY)
        while True:
            try:
                q = conn.recv()
            except EOFError:
                return
            if q is None:
                return
            scene.set_joint_positions(q)
            conn.send(scene.render(*(size_px or (None, None))))
    finally:
        scene.close()


class StandInTruth:
    """The deploying side's reader of a stand-in's truth at `url` (http://HOST:PORT/truth), for scoring only.

    timeout_s: how long one read may take [s]. Raises ReachError when the stand-in does not answer.
    """

    def __init__(self, url: str, timeout_s: float = 2.0) -> None:
        if not url.startswith(("http://", "https://")):
            raise ReachError(f"--score-truth takes the stand-in's truth URL, http://HOST:PORT{TRUTH_PATH} "
                             f"(reach-stack mock-arm --serve-truth prints it), got {url!r}")
        self.url = url
        self.timeout_s = timeout_s

    def read(self) -> TruthReading:
        """The stand-in's truth now. Raises ReachError when it cannot be read."""
        try:
            with urllib.request.urlopen(self.url, timeout=self.timeout_s) as response:  # noqa: S310 (http URL)
                data = json.loads(response.read())
        except (urllib.error.URLError, OSError, ValueError) as exc:
            raise ReachError(f"cannot read the stand-in's truth at {self.url}: {exc}; is `reach-stack mock-arm "
                             "--serve-truth` running there?") from None
        return TruthReading.from_json(data)

    def check_target(self, target_m: np.ndarray | None) -> None:
        """Raise ReachError unless the stand-in has a target placed and it is `target_m` [m] (within
        TARGET_MISMATCH_M; None: any, the one deploy's camera finds)."""
        placed = self.read().target_m
        if placed is None:
            where = "X Y Z" if target_m is None else " ".join(map(str, np.round(target_m, 4).tolist()))
            raise ReachError(f"the stand-in at {self.url} has no target placed; start it with --target {where}, "
                             "the point deploy reaches for")
        if target_m is None:
            return
        given = np.round(np.asarray(target_m, dtype=float), 4).tolist()
        if np.linalg.norm(placed - target_m) > TARGET_MISMATCH_M:
            raise ReachError(f"deploy's --target {given} m is not the stand-in's target "
                             f"{np.round(placed, 4).tolist()} m: give both the same point")
