"""The observation pipeline, identical for simulated and hardware frames.

Any camera frame (H x W x 3 RGB, H x W x 4 RGBA, H x W x 1 or H x W grayscale; uint8; any size)
becomes one 84 x 84 grayscale uint8 frame (`preprocess_frame`), and `FrameStack` keeps the last
4 of them as the network's `(4, 84, 84)` uint8 observation, oldest first. At an episode start the
first frame fills the whole stack; the replay buffer reproduces exactly this convention.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from policies.errors import ObservationError


@dataclass(frozen=True)
class ObservationSpec:
    """What the networks consume: `frames` stacked grayscale frames of `height` x `width` pixels."""

    frames: int = 4
    height: int = 84
    width: int = 84
    dtype: str = "uint8"
    color: str = "gray"

    @property
    def shape(self) -> tuple[int, int, int]:
        """The stacked observation shape `(frames, height, width)`."""
        return (self.frames, self.height, self.width)

    @property
    def frame_shape(self) -> tuple[int, int]:
        """One preprocessed frame's shape `(height, width)`."""
        return (self.height, self.width)

    def to_dict(self) -> dict[str, object]:
        """Plain-python form (for checkpoint metadata)."""
        return asdict(self)


OBSERVATION_SPEC = ObservationSpec()

# cv2 conversion to grayscale by channel count; 1-channel frames are already gray.
_TO_GRAY = {3: cv2.COLOR_RGB2GRAY, 4: cv2.COLOR_RGBA2GRAY}


def preprocess_frame(frame: np.ndarray, spec: ObservationSpec = OBSERVATION_SPEC) -> np.ndarray:
    """One camera frame -> `spec.frame_shape` grayscale uint8 (cv2.cvtColor, cv2.resize INTER_AREA).

    Raises ObservationError for a non-array, non-uint8 dtype, an empty frame, or a shape that is
    not H x W, H x W x 1, H x W x 3 (RGB) or H x W x 4 (RGBA).
    """
    if not isinstance(frame, np.ndarray):
        raise ObservationError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise ObservationError(
            f"frame dtype is {frame.dtype}; expected uint8 (0..255). Convert floats in [0, 1] with "
            "(frame * 255).round().astype(np.uint8)"
        )
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[:, :, 0]
    if frame.ndim == 3 and frame.shape[2] in _TO_GRAY:
        if frame.shape[0] == 0 or frame.shape[1] == 0:
            raise ObservationError(f"frame is empty (shape {frame.shape})")
        frame = cv2.cvtColor(np.ascontiguousarray(frame), _TO_GRAY[frame.shape[2]])
    elif frame.ndim != 2:
        raise ObservationError(
            f"frame shape {frame.shape} not understood; expected H x W (gray), H x W x 1, "
            "H x W x 3 (RGB) or H x W x 4 (RGBA)"
        )
    if frame.size == 0:
        raise ObservationError(f"frame is empty (shape {frame.shape})")
    if frame.shape == spec.frame_shape:
        return np.ascontiguousarray(frame)
    return cv2.resize(frame, (spec.width, spec.height), interpolation=cv2.INTER_AREA)


class FrameStack:
    """The last `spec.frames` preprocessed frames as one `(frames, 84, 84)` uint8 observation."""

    def __init__(self, spec: ObservationSpec = OBSERVATION_SPEC) -> None:
        if spec.frames < 1:
            raise ObservationError(f"FrameStack needs frames >= 1, got {spec.frames}")
        self.spec = spec
        self._frames: deque[np.ndarray] = deque(maxlen=spec.frames)

    def reset(self, first_frame: np.ndarray) -> np.ndarray:
        """Start an episode: the stack is `first_frame` repeated; returns the observation."""
        gray = preprocess_frame(first_frame, self.spec)
        self._frames.clear()
        self._frames.extend([gray] * self.spec.frames)
        return self.observation()

    def push(self, frame: np.ndarray) -> np.ndarray:
        """Append the newest frame (dropping the oldest); returns the observation.

        Raises ObservationError if `reset` has not been called yet.
        """
        if not self._frames:
            raise ObservationError("FrameStack.push before reset(first_frame); call reset at episode start")
        self._frames.append(preprocess_frame(frame, self.spec))
        return self.observation()

    def observation(self) -> np.ndarray:
        """A fresh `(frames, height, width)` uint8 array, oldest frame first."""
        if not self._frames:
            raise ObservationError("FrameStack is empty; call reset(first_frame) first")
        return np.stack(self._frames)


def check_observation_batch(obs: np.ndarray, spec: ObservationSpec = OBSERVATION_SPEC) -> np.ndarray:
    """`obs` as a `(B, frames, H, W)` uint8 batch (a single `(frames, H, W)` gets B = 1).

    Raises ObservationError for another dtype or shape.
    """
    obs = np.asarray(obs)
    if obs.ndim == len(spec.shape):
        obs = obs[None]
    if obs.dtype != np.uint8 or obs.shape[1:] != spec.shape:
        raise ObservationError(
            f"observation must be uint8 {spec.shape} or a batch (B, *{spec.shape}); "
            f"got {obs.dtype} {obs.shape}. Build it with FrameStack"
        )
    return obs


def split_observation(obs: Any, joint_dim: int, spec: ObservationSpec = OBSERVATION_SPEC
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """An observation (or batch) as (uint8 pixels `(B, 4, 84, 84)`, float32 joints `(B, joint_dim)` or None).

    Raises ObservationError for pixels of the wrong shape or dtype, for a dict where plain pixels are
    expected or the other way round, and for joint angles of the wrong length or not finite.
    """
    if not joint_dim:
        if isinstance(obs, dict):
            raise ObservationError("this policy sees pixels only, but the observation holds joint angles: "
                                   "use an env without joint_input")
        return check_observation_batch(obs, spec), None
    if not isinstance(obs, dict) or "pixels" not in obs or "joints" not in obs:
        raise ObservationError(f"this policy also reads {joint_dim} joint angles: the observation must be "
                               "{'pixels': ..., 'joints': ...} (ReachEnv with joint_input)")
    pixels = check_observation_batch(obs["pixels"], spec)
    joints = np.asarray(obs["joints"], dtype=np.float32)
    joints = joints[None] if joints.ndim == 1 else joints
    if joints.shape != (len(pixels), joint_dim) or not np.isfinite(joints).all():
        raise ObservationError(f"joints must be {joint_dim} finite values per observation, got shape "
                               f"{np.shape(obs['joints'])}")
    return pixels, np.ascontiguousarray(joints)
