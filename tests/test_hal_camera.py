"""Cameras: SimCamera stamps rendered frames; OpenCVCamera on a real video file the test writes."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.camera import OpenCVCamera, SimCamera
from hal.errors import CameraError, CameraNotFoundError, CameraTimeoutError, StaleFrameError

SIZE = 32
# Ten well separated RGB colours, one per frame.
COLOURS = [
    (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (255, 0, 255),
    (0, 255, 255), (255, 255, 255), (0, 0, 0), (128, 64, 0), (0, 128, 192),
]  # fmt: skip


def write_video(path: Path, fps: float, colours=COLOURS) -> Path:
    """An MJPG .avi of solid-colour SIZE x SIZE frames (colours given as RGB)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (SIZE, SIZE))
    assert writer.isOpened(), "OpenCV could not create an MJPG writer"
    for rgb in colours:
        writer.write(np.full((SIZE, SIZE, 3), rgb[::-1], dtype=np.uint8))  # the writer takes BGR
    writer.release()
    return path


def colour_index(image: np.ndarray) -> int:
    """Index of the COLOURS entry nearest the image's mean colour; fails if none is close."""
    mean = image.reshape(-1, 3).mean(axis=0)
    dist = np.abs(np.asarray(COLOURS, dtype=float) - mean).max(axis=1)
    best = int(np.argmin(dist))
    assert dist[best] < 20, f"mean colour {mean} matches none of the written colours"
    return best


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_opencv_camera_replays_a_file_in_order_as_rgb_then_reports_end_of_stream(tmp_path):
    video = write_video(tmp_path / "colours.avi", fps=100.0)
    seen = []
    with OpenCVCamera(str(video), timeout_s=2.0) as cam:
        while True:
            try:
                frame = cam.read()
            except CameraTimeoutError as exc:
                assert "end of stream" in str(exc)
                break
            assert frame.image.shape == (SIZE, SIZE, 3) and frame.image.dtype == np.uint8
            seen.append((colour_index(frame.image), frame.timestamp_s))
    indices = [i for i, _ in seen]
    # the reader keeps the newest frame, so a busy machine may skip some; the order is what a BGR/RGB swap
    # breaks (red <-> blue are indices 0 and 2), and the last frame must arrive before "end of stream"
    assert indices == sorted(set(indices)), f"frames out of order or repeated: {indices}"
    assert indices[-1] == len(COLOURS) - 1 and len(indices) >= len(COLOURS) // 2
    stamps = [t for _, t in seen]
    assert stamps == sorted(stamps)
    assert not cam.is_open


def test_opencv_camera_resizes_to_the_requested_size(tmp_path):
    video = write_video(tmp_path / "colours.avi", fps=100.0)
    with OpenCVCamera(str(video), width=16, height=12) as cam:
        frame = cam.read()
    assert frame.image.shape == (12, 16, 3)
    assert colour_index(frame.image) == 0


def test_opencv_camera_times_out_when_no_new_frame_arrives(tmp_path):
    video = write_video(tmp_path / "slow.avi", fps=1.0)  # next frame only after 1 s
    with OpenCVCamera(str(video), timeout_s=0.2) as cam:
        cam.read()
        start = time.monotonic()
        with pytest.raises(CameraTimeoutError, match="no new frame within 0.2 s"):
            cam.read()
        assert 0.15 < time.monotonic() - start < 0.9


def test_opencv_camera_refuses_a_stale_frame(tmp_path):
    clock = FakeClock()
    video = write_video(tmp_path / "slow.avi", fps=1.0)
    with OpenCVCamera(str(video), timeout_s=2.0, max_age_s=0.5, clock=clock) as cam:
        deadline = time.monotonic() + 2.0
        while cam.frames_received == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        clock.t += 0.8  # the frame captured at t=100 is now 0.8 s old
        with pytest.raises(StaleFrameError, match="0.800 s old"):
            cam.read()


def test_opencv_camera_read_accepts_a_fresh_frame_within_max_age(tmp_path):
    clock = FakeClock()
    video = write_video(tmp_path / "colours.avi", fps=100.0)
    with OpenCVCamera(str(video), max_age_s=0.5, clock=clock) as cam:
        frame = cam.read()
    assert frame.timestamp_s == 100.0


def test_missing_file_names_the_path_and_why(tmp_path):
    missing = tmp_path / "nope.avi"
    with pytest.raises(CameraNotFoundError, match=r"nope\.avi.*no such file"):
        OpenCVCamera(str(missing)).open()


def test_missing_device_index_names_the_device():
    with pytest.raises(CameraNotFoundError, match=r"camera 99.*(/dev/video99|could not open)"):
        OpenCVCamera(99).open()


def test_a_file_opencv_cannot_decode_is_reported(tmp_path):
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"this is not a video")
    with pytest.raises(CameraNotFoundError, match="could not open"):
        OpenCVCamera(str(junk)).open()


def test_reading_a_closed_camera_says_to_open_it():
    cam = SimCamera(lambda: np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(CameraError, match="not open"):
        cam.read()


def test_sim_camera_stamps_rendered_frames_with_its_clock():
    clock = FakeClock()
    image = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    with SimCamera(lambda: image, clock=clock) as cam:
        frame = cam.read()
        assert frame.timestamp_s == 100.0
        np.testing.assert_array_equal(frame.image, image)
        clock.t += 1.0
        assert cam.read().timestamp_s == 101.0
    cam.close()  # idempotent
    assert not cam.is_open


def test_sim_camera_refuses_a_render_of_the_wrong_format():
    with SimCamera(lambda: np.zeros((4, 4), np.float32)) as cam, pytest.raises(CameraError, match="H x W x 3"):
        cam.read()
