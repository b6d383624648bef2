"""What a policy observes, typed: `ObservationSpec`, `Observation`, `ObservationBatch`, and the frame pipeline.

An `ObservationSpec` says what a policy reads: a stack of `frames` grayscale uint8 frames of
`height` x `width` pixels, with `zoom` a second view beside each (the part of the camera's view around the
target, magnified `zoom` times: `hal.camera.ImageWindow`), and, with proprioception, `joints` measured joint
angles normalised to [-1, 1] over their limits (None: pixels only). It is built once, by the env that produces
observations (`reach_stack.env.ReachEnv.observation_spec`) or from a policy file (`CheckpointMetadata.observation`), and
every consumer (network, agent, replay buffer, policies) takes it or the network that holds it.

An `Observation` is one step's `pixels` `(frames * views, H, W)` uint8 (the views of each frame side by side in
the channel axis: wide, zoomed; oldest frame first) and `joints` `(n,)` float32 (or None); an
`ObservationBatch` is B of them stacked, as the replay buffer and the networks read them.
`ObservationSpec.batch` checks either against the spec and raises ObservationError saying what differs.

The gymnasium boundary: `ReachEnv.reset`/`step` return gymnasium's form (the `(frames, H, W)` array of a Box
space, or a {"pixels", "joints"} dict of a Dict space where joints are read), because gymnasium's checkers
and wrappers, vector envs and stable-baselines3 read the env through its `observation_space`. Our own
consumers read it through one function, `Observation.from_gym` (`ObservationBatch.from_gym` for a vector
env's batch); `Observation.to_gym` is the way back.

The frame pipeline, identical for simulated and hardware frames: any camera frame (H x W x 3 RGB,
H x W x 4 RGBA, H x W x 1 or H x W grayscale; uint8; any size) becomes one 84 x 84 grayscale uint8 frame
(`preprocess_frame`), and `FrameStack` keeps the last 4 of them as the `(4, 84, 84)` pixels, oldest first.
At an episode start the first frame fills the whole stack; the replay buffer reproduces exactly this
convention.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np

from hal.camera import centre_crop
from policies.errors import ObservationError

JOINT_RANGE = (-1.0, 1.0)
"""The range of the normalised joint angles: [lower, upper] of each joint's limits maps onto it."""


@dataclass(frozen=True)
class ObservationSpec:
    """What a policy observes: `frames` stacked grayscale uint8 frames of `height` x `width` pixels and, where
    `joints` is a count, that many joint angles in [-1, 1] (None: pixels only).

    Raises ObservationError for frames, height or width below 1, joints below 1, or a dtype or colour other
    than uint8 gray (the only pixels the pipeline makes).
    """

    frames: int = 4
    height: int = 84
    width: int = 84
    dtype: str = "uint8"
    color: str = "gray"
    joints: int | None = None
    zoom: float | None = None

    def __post_init__(self) -> None:
        if self.zoom is not None and not (isinstance(self.zoom, int | float) and not isinstance(self.zoom, bool)
                                          and np.isfinite(self.zoom) and self.zoom > 1.0):
            raise ObservationError(f"zoom is the second view's magnification, a number above 1 (e.g. 4), or None "
                                   f"for one view; got {self.zoom!r}")
        sizes = (self.frames, self.height, self.width)
        if not all(_is_count(v) for v in sizes):
            raise ObservationError(f"frames, height and width must be integers >= 1, got {sizes}")
        if self.joints is not None and not _is_count(self.joints):
            raise ObservationError(f"joints must be a count >= 1 of joint angles, or None for pixels only; got "
                                   f"{self.joints!r}")
        if (self.dtype, self.color) != ("uint8", "gray"):
            raise ObservationError(f"observations are uint8 gray frames (preprocess_frame), got {self.dtype} "
                                   f"{self.color}")

    @property
    def views(self) -> int:
        """Views per frame: 1 (the camera's), or 2 with `zoom` (the camera's and the zoomed window)."""
        return 1 if self.zoom is None else 2

    @property
    def shape(self) -> tuple[int, int, int]:
        """The pixels' shape `(frames * views, height, width)`."""
        return (self.frames * self.views, self.height, self.width)

    @property
    def slot_shape(self) -> tuple[int, ...]:
        """One time step's pixels, as the replay buffer stores them: `(height, width)`, or `(views, height,
        width)` with a zoomed view."""
        return self.frame_shape if self.views == 1 else (self.views, *self.frame_shape)

    def newest(self, pixels: np.ndarray) -> np.ndarray:
        """The newest time step of a `(frames * views, H, W)` stack, in `slot_shape`."""
        return pixels[-1] if self.views == 1 else pixels[-self.views:]

    @property
    def frame_shape(self) -> tuple[int, int]:
        """One preprocessed frame's shape `(height, width)`."""
        return (self.height, self.width)

    @property
    def joint_count(self) -> int:
        """The joint angles read beside the pixels (0 for pixels only)."""
        return self.joints or 0

    def to_dict(self) -> dict[str, object]:
        """Plain-python form (checkpoint metadata, replay settings); `joints` and `zoom` only where they are
        set, so a one-view, pixel-only spec's table is frames, height, width, dtype, color."""
        data = asdict(self)
        for optional in ("joints", "zoom"):
            if data[optional] is None:
                del data[optional]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ObservationSpec:
        """The spec of `to_dict()`'s table; a missing `joints` (or 0) is pixels only.

        Raises ObservationError for a non-table, unknown keys or values out of range.
        """
        if not isinstance(data, Mapping):
            raise ObservationError(f"an observation spec is a table of frames, height, width, dtype, color and "
                                   f"joints, got {type(data).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(map(str, set(data) - set(names)))
        if unknown:
            raise ObservationError(f"observation spec keys are {', '.join(names)}; unknown: {', '.join(unknown)}")
        values = dict(data)
        if type(values.get("joints")) is int and values["joints"] == 0:
            values["joints"] = None
        return cls(**values)

    def batch(self, obs: Observation | ObservationBatch) -> ObservationBatch:
        """`obs` (one observation, or a batch) as a checked batch: pixels uint8 `(B, *shape)`, joints float32
        `(B, joints)` (None for pixels only), both C-contiguous.

        Raises ObservationError for something that is not an Observation or ObservationBatch (a gymnasium
        observation becomes one with `Observation.from_gym`), pixels of another dtype or shape, joints missing,
        unexpected, of another length or not finite.
        """
        if isinstance(obs, Observation):
            if np.ndim(obs.pixels) != len(self.shape):
                raise ObservationError(f"one observation's pixels are {self.shape}, got shape {np.shape(obs.pixels)}; "
                                       "a batch is an ObservationBatch")
            pixels = check_observation_batch(obs.pixels, self)
            joints = None if obs.joints is None else np.asarray(obs.joints, dtype=np.float32)[None]
        elif isinstance(obs, ObservationBatch):
            pixels = np.asarray(obs.pixels)
            if pixels.ndim != len(self.shape) + 1:
                raise ObservationError(f"batch pixels must be (B, *{self.shape}), got shape {pixels.shape}")
            pixels = check_observation_batch(pixels, self)
            joints = None if obs.joints is None else np.asarray(obs.joints, dtype=np.float32)
        else:
            raise ObservationError(f"expected an Observation (or ObservationBatch), got {type(obs).__name__}; a "
                                   "gymnasium observation of ReachEnv becomes one with Observation.from_gym(obs)")
        return ObservationBatch(np.ascontiguousarray(pixels), self._checked_joints(joints, len(pixels)))

    def _checked_joints(self, joints: np.ndarray | None, n: int) -> np.ndarray | None:
        if self.joints is None:
            if joints is not None:
                raise ObservationError("this policy sees pixels only, but the observation holds joint angles: use an "
                                       "env that does not read them (ReachConfig.joint_input=False)")
            return None
        if joints is None:
            raise ObservationError(f"this policy also reads {self.joints} joint angles, but the observation has "
                                   "pixels only: use an env that reads them (ReachConfig.joint_input=True)")
        if joints.shape != (n, self.joints) or not np.isfinite(joints).all():
            raise ObservationError(f"joints must be {self.joints} finite values per observation, got shape "
                                   f"{joints.shape[1:] if joints.ndim > 1 else joints.shape}")
        return np.ascontiguousarray(joints)


def _is_count(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 1


OBSERVATION_SPEC = ObservationSpec()
"""The paper's observation: 4 stacked 84 x 84 gray frames, pixels only."""


@dataclass(frozen=True, eq=False)
class Observation:
    """One step's observation: `pixels` `(frames, H, W)` uint8, oldest frame first, and `joints` `(n,)` float32
    in [-1, 1] (None for pixels only). Checked against a spec by `ObservationSpec.batch`."""

    pixels: np.ndarray
    joints: np.ndarray | None = None

    @classmethod
    def from_gym(cls, obs: np.ndarray | Mapping[str, np.ndarray]) -> Observation:
        """What `ReachEnv.reset`/`step`/`observe` return (its Box array, or its Dict's {"pixels", "joints"}) as
        an Observation. Raises ObservationError for anything else."""
        if isinstance(obs, np.ndarray):
            return cls(obs)
        if isinstance(obs, Mapping) and set(obs) == {"pixels", "joints"}:
            return cls(np.asarray(obs["pixels"]), np.asarray(obs["joints"], dtype=np.float32))
        raise ObservationError(f"a gymnasium observation of ReachEnv is a pixel array or a {{'pixels', 'joints'}} "
                               f"dict, got {type(obs).__name__}"
                               + (f" with keys {sorted(map(str, obs))}" if isinstance(obs, Mapping) else ""))

    def to_gym(self) -> np.ndarray | dict[str, np.ndarray]:
        """The gymnasium form (`from_gym`'s input): the pixels, or a {"pixels", "joints"} dict."""
        if self.joints is None:
            return self.pixels
        return {"pixels": self.pixels, "joints": self.joints}


@dataclass(frozen=True, eq=False)
class ObservationBatch:
    """B observations stacked: `pixels` `(B, frames, H, W)` uint8 and `joints` `(B, n)` float32 (or None)."""

    pixels: np.ndarray
    joints: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.pixels)

    def row(self, i: int) -> Observation:
        """Observation `i` of the batch."""
        return Observation(self.pixels[i], None if self.joints is None else self.joints[i])

    def select(self, rows: np.ndarray) -> ObservationBatch:
        """The batch of `rows` (a boolean mask or indices)."""
        return ObservationBatch(self.pixels[rows], None if self.joints is None else self.joints[rows])

    @classmethod
    def stack(cls, observations: Sequence[Observation]) -> ObservationBatch:
        """The batch of `observations` in order. Raises ObservationError for an empty sequence or one that
        mixes observations with and without joints."""
        if not observations:
            raise ObservationError("cannot stack an empty sequence of observations")
        with_joints = {o.joints is not None for o in observations}
        if len(with_joints) > 1:
            raise ObservationError("cannot stack observations with and without joint angles")
        joints = np.stack([o.joints for o in observations]) if with_joints == {True} else None
        return cls(np.stack([o.pixels for o in observations]), joints)

    @classmethod
    def from_gym(cls, obs: np.ndarray | Mapping[str, np.ndarray]) -> ObservationBatch:
        """A gymnasium vector env's batch of ReachEnv observations (a `(B, ...)` array, or a dict of them) as a
        batch. Raises ObservationError for anything else."""
        single = Observation.from_gym(obs)
        return cls(single.pixels, single.joints)


# cv2 conversion to grayscale by channel count; 1-channel frames are already gray.
_TO_GRAY = {3: cv2.COLOR_RGB2GRAY, 4: cv2.COLOR_RGBA2GRAY}


def preprocess_frame(frame: np.ndarray, spec: ObservationSpec = OBSERVATION_SPEC) -> np.ndarray:
    """One camera frame -> `spec.frame_shape` grayscale uint8 (cv2.cvtColor, cv2.resize INTER_AREA).

    A frame of another aspect ratio is cropped to its centre first (`hal.camera.centre_crop`): the
    simulated camera is square with the same vertical field of view as a real one, so the centre square
    of a 4:3 frame is the view a policy was trained on (measured on the stand-in arm: the whole 640x480
    frame squashed to 84x84 differs from the 84x84 render by 8.3 grey levels on average, its centre
    square by 2.0).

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
    return cv2.resize(centre_crop(frame, spec.width, spec.height), (spec.width, spec.height),
                      interpolation=cv2.INTER_AREA)


class FrameStack:
    """The last `spec.frames` preprocessed time steps as an observation's `(frames * views, height, width)` uint8
    pixels: each step's camera frame and, for a spec with `zoom`, its zoomed window beside it (a window not
    known yet, e.g. a target not found, is a black frame)."""

    def __init__(self, spec: ObservationSpec = OBSERVATION_SPEC) -> None:
        self.spec = spec
        self._frames: deque[np.ndarray] = deque(maxlen=spec.frames)

    def reset(self, first_frame: np.ndarray, window: np.ndarray | None = None) -> np.ndarray:
        """Start an episode: the stack is the first step (`first_frame`, its `window`) repeated; returns the
        observation. Raises ObservationError as `preprocess_frame`, or for a window given to a one-view spec."""
        step = self._step(first_frame, window)
        self._frames.clear()
        self._frames.extend([step] * self.spec.frames)
        return self.observation()

    def push(self, frame: np.ndarray, window: np.ndarray | None = None) -> np.ndarray:
        """Append the newest step (dropping the oldest); returns the observation.

        Raises ObservationError if `reset` has not been called yet, and as `reset`.
        """
        if not self._frames:
            raise ObservationError("FrameStack.push before reset(first_frame); call reset at episode start")
        self._frames.append(self._step(frame, window))
        return self.observation()

    def _step(self, frame: np.ndarray, window: np.ndarray | None) -> np.ndarray:
        """One step's views, `(views, height, width)`."""
        gray = preprocess_frame(frame, self.spec)
        if self.spec.views == 1:
            if window is not None:
                raise ObservationError("this observation has one view: a zoomed window is read only for a spec "
                                       "with zoom")
            return gray[None]
        zoomed = np.zeros_like(gray) if window is None else preprocess_frame(window, self.spec)
        return np.stack([gray, zoomed])

    def observation(self) -> np.ndarray:
        """A fresh `(frames * views, height, width)` uint8 array, oldest step first."""
        if not self._frames:
            raise ObservationError("FrameStack is empty; call reset(first_frame) first")
        return np.concatenate(self._frames)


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
