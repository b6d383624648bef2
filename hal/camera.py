"""Cameras: one `Camera` interface, a simulated camera and an OpenCV camera.

`Camera.read(max_age_s)` returns a `Frame` (H x W x 3 uint8 RGB + capture timestamp) and
refuses a frame older than `max_age_s` (StaleFrameError). `Camera.read_window(window)` returns one frame and,
from the same capture, the part of its view that an `ImageWindow` names (a zoomed view): a real camera crops
its frame; a simulated one may render the window directly, which gives the same picture at less cost.
`OpenCVCamera` reads in a background thread, because `cv2.VideoCapture.read()` can block: `read()` returns the newest
frame not returned before, waiting up to `timeout_s` for one (CameraTimeoutError).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.errors import CameraError, CameraNotFoundError, CameraTimeoutError, StaleFrameError
from hal.types import Frame

Clock = Callable[[], float]


def centre_crop(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """The largest centred part of `image` (H x W [x C]) with the aspect ratio width:height; `image` itself
    when it has that ratio already. Resizing a frame of another ratio without this squashes it: a 4:3
    camera's frame would show a policy trained on a square view a wider, distorted one."""
    h, w = image.shape[:2]
    if h * width == w * height:
        return image
    if w * height > h * width:  # too wide: keep the full height
        keep = max(1, round(h * width / height))
        left = (w - keep) // 2
        return image[:, left:left + keep]
    keep = max(1, round(w * height / width))
    top = (h - keep) // 2
    return image[top:top + keep]


@dataclass(frozen=True)
class ImageWindow:
    """A square part of a camera's view: the view is the centre square of its frame (`centre_crop`), with
    normalised coordinates x (right) and y (up) in [-1, 1], as OpenGL's device coordinates. The window is
    centred at (`centre_x`, `centre_y`) and spans `half` of the view's half-width each way, so 1 / `half` is
    its magnification. It always lies inside the view: a centre nearer the edge than `half` is moved in
    (`clamped`), so a cropped and a rendered window show the same part.

    Raises CameraError for a `half` outside (0, 1] or a centre that is not finite.
    """

    centre_x: float
    centre_y: float
    half: float

    def __post_init__(self) -> None:
        if not 0.0 < self.half <= 1.0:
            raise CameraError(f"an image window's half size is a fraction of the view in (0, 1], got {self.half}")
        if not (np.isfinite(self.centre_x) and np.isfinite(self.centre_y)):
            raise CameraError(f"an image window's centre must be finite, got ({self.centre_x}, {self.centre_y})")

    def clamped(self) -> ImageWindow:
        """This window moved inside the view (its centre within 1 - half of the middle on each axis)."""
        limit = 1.0 - self.half
        return ImageWindow(float(np.clip(self.centre_x, -limit, limit)), float(np.clip(self.centre_y, -limit, limit)),
                           self.half)

    def crop(self, image: np.ndarray) -> np.ndarray:
        """The window's pixels of a frame `image` (H x W [x C]): of its centre square, the clamped window's
        square of about `half` x the square's side (at least one pixel)."""
        square = centre_crop(image, 1, 1)
        side = square.shape[0]
        window = self.clamped()
        size = max(1, round(window.half * side))
        left = round((window.centre_x + 1.0) / 2.0 * side - size / 2.0)
        top = round((1.0 - window.centre_y) / 2.0 * side - size / 2.0)
        left, top = min(max(left, 0), side - size), min(max(top, 0), side - size)
        return square[top:top + size, left:left + size]


class Camera(ABC):
    """A source of RGB frames. Open with `open()` or `with camera:`; `close()` is idempotent.

    `max_age_s` (constructor) is the default age limit of `read()`; None: no limit.
    """

    def __init__(self, name: str, max_age_s: float | None = None, clock: Clock = time.monotonic) -> None:
        self.name = name
        self.max_age_s = max_age_s
        self._clock = clock
        self._open = False

    @property
    def is_open(self) -> bool:
        """True between open() and close()."""
        return self._open

    def open(self) -> Camera:
        """Open the device (no-op when open). Raises CameraNotFoundError naming the device and why."""
        if not self._open:
            self._open_device()
            self._open = True
        return self

    def close(self) -> None:
        """Release the device; safe to call more than once."""
        if self._open:
            self._open = False
            self._close_device()

    def read(self, max_age_s: float | None = None) -> Frame:
        """The next frame; refuses one older than `max_age_s` [s] (default: the constructor's).

        Raises CameraError when not open, CameraTimeoutError, StaleFrameError.
        """
        if not self._open:
            raise CameraError(f"camera {self.name} is not open: call open() or use `with camera:`")
        frame = self._read_frame()
        limit = self.max_age_s if max_age_s is None else max_age_s
        if limit is not None:
            age = self._clock() - frame.timestamp_s
            if age > limit:
                raise StaleFrameError(
                    f"camera {self.name}: newest frame is {age:.3f} s old (max {limit} s); "
                    "the device may have stalled: check it or raise max_age_s"
                )
        return frame

    def read_window(self, window: ImageWindow, max_age_s: float | None = None) -> tuple[Frame, np.ndarray]:
        """The next frame (as `read`) and, from the same capture, `window`'s part of its view (RGB uint8).

        Raises as `read`.
        """
        frame = self.read(max_age_s)
        return frame, self._window_image(frame, window)

    def _window_image(self, frame: Frame, window: ImageWindow) -> np.ndarray:
        """`window`'s part of `frame` (a crop; a simulated camera may render it instead)."""
        return window.crop(frame.image)

    def __enter__(self) -> Camera:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abstractmethod
    def _open_device(self) -> None:
        """Open the underlying device."""

    @abstractmethod
    def _close_device(self) -> None:
        """Release the underlying device."""

    @abstractmethod
    def _read_frame(self) -> Frame:
        """One frame with its capture timestamp (from the camera's clock)."""


class SimCamera(Camera):
    """Frames from a render callable (e.g. pybullet's TinyRenderer), stamped with `clock()`.

    `render()` must return an H x W x 3 uint8 RGB array. `render_window(window)`, where given, renders an
    `ImageWindow` of the same view (clamped into it, as `ImageWindow.crop` does) directly at the frame's size
    (a narrower frustum: more detail than a crop of a small render); without it a window is cropped from the
    frame.
    """

    def __init__(
        self,
        render: Callable[[], np.ndarray],
        clock: Clock = time.monotonic,
        max_age_s: float | None = None,
        name: str = "sim",
        render_window: Callable[[ImageWindow], np.ndarray] | None = None,
    ) -> None:
        super().__init__(name=name, max_age_s=max_age_s, clock=clock)
        self._render = render
        self._render_window = render_window

    def _window_image(self, frame: Frame, window: ImageWindow) -> np.ndarray:
        if self._render_window is None:
            return super()._window_image(frame, window)
        return np.asarray(self._render_window(window))

    def _open_device(self) -> None:
        pass

    def _close_device(self) -> None:
        pass

    def _read_frame(self) -> Frame:
        image = np.asarray(self._render())
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise CameraError(
                f"camera {self.name}: render() must return an H x W x 3 uint8 RGB array, "
                f"got shape {image.shape} dtype {image.dtype}"
            )
        return Frame(image=image, timestamp_s=self._clock())


def _is_file_like(source: str) -> bool:
    """A plain path (not a URL or a GStreamer pipeline)."""
    return "://" not in source and "!" not in source


class OpenCVCamera(Camera):
    """A `cv2.VideoCapture` on a device index, a video file or a URL.

    width/height [px]: requested frame size (asked of the device; frames of another size are cropped to
    its aspect ratio at their centre, then resized). timeout_s: how long `read()` waits for a new frame.
    A video file is replayed at its own frame rate, like a live camera; its end raises CameraTimeoutError
    ("end of stream").
    """

    def __init__(
        self,
        source: int | str,
        width: int | None = None,
        height: int | None = None,
        timeout_s: float = 1.0,
        max_age_s: float | None = None,
        clock: Clock = time.monotonic,
    ) -> None:
        super().__init__(name=repr(source), max_age_s=max_age_s, clock=clock)
        if (width is None) != (height is None):
            raise CameraError(f"camera {source!r}: give both width and height or neither")
        if timeout_s <= 0:
            raise CameraError(f"camera {source!r}: timeout_s must be positive, got {timeout_s}")
        self.source = source
        self.width = width
        self.height = height
        self.timeout_s = timeout_s
        self.frames_received = 0
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._latest_id = 0
        self._returned_id = 0
        self._end_reason: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ device
    def _open_device(self) -> None:
        import cv2  # lazy: `import hal` stays light

        self._check_exists()
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            raise CameraNotFoundError(
                f"cannot open camera {self.source!r}: cv2.VideoCapture could not open it "
                "(unsupported format, device busy, or unreachable URL)"
            )
        if self.width is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        is_file = isinstance(self.source, str) and os.path.isfile(self.source)
        fps = cap.get(cv2.CAP_PROP_FPS) if is_file else 0.0
        period_s = 1.0 / fps if fps and np.isfinite(fps) and fps > 0 else 0.0
        self._stop.clear()
        self._latest, self._latest_id, self._returned_id, self._end_reason = None, 0, 0, None
        self.frames_received = 0
        self._thread = threading.Thread(
            target=self._reader, args=(cap, period_s, is_file), name=f"camera-{self.source}", daemon=True
        )
        self._thread.start()

    def _check_exists(self) -> None:
        """A clearer why than OpenCV's for a missing file or /dev/video device."""
        if isinstance(self.source, str):
            if _is_file_like(self.source) and not os.path.exists(self.source):
                raise CameraNotFoundError(f"cannot open camera {self.source!r}: no such file")
            return
        if isinstance(self.source, bool) or not isinstance(self.source, int) or self.source < 0:
            raise CameraNotFoundError(
                f"cannot open camera {self.source!r}: a source is a device index >= 0, a file path or a URL"
            )
        device = f"/dev/video{self.source}"
        if sys.platform.startswith("linux") and not os.path.exists(device):
            present = sorted(d for d in os.listdir("/dev") if d.startswith("video"))
            raise CameraNotFoundError(
                f"cannot open camera {self.source}: {device} does not exist "
                f"(video devices here: {', '.join(present) or 'none'})"
            )

    def _close_device(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            # A read blocked inside OpenCV cannot be interrupted; the thread releases the device.
            self._thread.join(timeout=self.timeout_s)
            self._thread = None

    def _reader(self, cap, period_s: float, is_file: bool) -> None:
        """Thread body: keep the newest frame; a file is paced at its frame rate (period_s)."""
        import cv2

        next_due = time.monotonic()
        try:
            while not self._stop.is_set():
                ok, bgr = cap.read()
                if not ok:
                    self._finish("end of stream" if is_file else "the device returned no frame (disconnected?)")
                    return
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                if self.width is not None and rgb.shape[:2] != (self.height, self.width):
                    rgb = cv2.resize(centre_crop(rgb, self.width, self.height), (self.width, self.height),
                                     interpolation=cv2.INTER_AREA)
                with self._cond:
                    self._latest = Frame(image=rgb, timestamp_s=self._clock())
                    self._latest_id += 1
                    self.frames_received += 1
                    self._cond.notify_all()
                if period_s:
                    next_due += period_s
                    self._stop.wait(max(0.0, next_due - time.monotonic()))
        finally:
            cap.release()

    def _finish(self, reason: str) -> None:
        with self._cond:
            self._end_reason = reason
            self._cond.notify_all()

    def _read_frame(self) -> Frame:
        deadline = time.monotonic() + self.timeout_s
        with self._cond:
            while self._latest_id == self._returned_id:
                if self._end_reason is not None:
                    raise CameraTimeoutError(
                        f"camera {self.source!r}: {self._end_reason} after {self.frames_received} frames; "
                        "reopen it to read again"
                    )
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise CameraTimeoutError(
                        f"camera {self.source!r}: no new frame within {self.timeout_s} s; "
                        "check the device or raise timeout_s"
                    )
                self._cond.wait(remaining)
            self._returned_id = self._latest_id
            assert self._latest is not None
            return self._latest
