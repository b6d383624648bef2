"""A stand-in for a real arm in its own process, and the one thing a real arm lacks: its truth, for scoring.

`reach-stack mock-arm --camera-port PORT` runs mock drives on a bus another process reaches (udp_multicast,
socketcan) and serves the plant's camera as an MJPEG stream (hal.camera_stream.MjpegServer). `StandInScene`
is what that stream shows: the plant posed at the drives' actual joint positions, with the task's bodies (the
target ball where the user placed it, its shadow or stand, the tool marker) in the looks of a rig, rendered at the
plant camera's resolution (the policy camera's). It also knows the truth: where the tool really is and how far
from the target, served as JSON at `TRUTH_PATH` when asked (`--serve-truth`).

`StandInTruth(url)` reads that JSON on the deploying side, only where the user asks for it
(`deploy --score-truth URL`): the stand-in's simulator truth, for scoring; a real arm has none, and the
episodes themselves never see it. Lengths in metres.
"""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hal.sim.scene import SimScene
from reach_stack.errors import ReachError
from reach_stack.scene_objects import TargetBodies, TargetLooks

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


class StandInScene:
    """The stand-in's plant posed at `joint_positions()` [rad], with the task's bodies in `looks`.

    target_m: where the target ball is drawn (None: no target, no task bodies). `render()` and `truth()`
    may be called from any thread (one lock around the plant).
    """

    def __init__(self, plant: SimScene, joint_positions: Callable[[], np.ndarray], looks: TargetLooks,
                 target_m: np.ndarray | None) -> None:
        self.plant = plant
        self._joint_positions = joint_positions
        self._lock = threading.Lock()
        self.target_m = None if target_m is None else np.asarray(target_m, dtype=float).reshape(3).copy()
        self._bodies = None
        if self.target_m is not None:
            self._bodies = TargetBodies(plant, looks)
            self._bodies.place(self.target_m[None])

    def render(self) -> np.ndarray:
        """The plant camera's frame of the arm where its drives are, H x W x 3 uint8 RGB (the camera's size)."""
        q = self._joint_positions()
        with self._lock:
            self.plant.set_joint_positions(q)
            return self.plant.render()

    def truth(self) -> TruthReading:
        """Where the tool is now [m], the target and their distance [m]."""
        q = self._joint_positions()
        with self._lock:
            self.plant.set_joint_positions(q)
            tool = np.asarray(self.plant.ee_position(), dtype=float).copy()
        distance = None if self.target_m is None else float(np.linalg.norm(tool - self.target_m))
        return TruthReading(tool, self.target_m, distance)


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

    def check_target(self, target_m: np.ndarray) -> None:
        """Raise ReachError unless the stand-in's target is `target_m` [m] (within TARGET_MISMATCH_M)."""
        placed = self.read().target_m
        given = np.round(np.asarray(target_m, dtype=float), 4).tolist()
        if placed is None:
            raise ReachError(f"the stand-in at {self.url} has no target placed; start it with --target "
                             f"{' '.join(map(str, given))}, the point deploy reaches for")
        if np.linalg.norm(placed - target_m) > TARGET_MISMATCH_M:
            raise ReachError(f"deploy's --target {given} m is not the stand-in's target "
                             f"{np.round(placed, 4).tolist()} m: give both the same point")
