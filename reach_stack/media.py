"""Media a user looks at: MP4 videos of episodes, PNG filmstrips and plots."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from reach_stack.errors import ReachError


def write_mp4(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Write RGB uint8 frames (all the same size) to an MP4 (mp4v codec), atomically.

    Raises ReachError when there are no frames or OpenCV cannot open a writer.
    """
    if not frames:
        raise ReachError("no frames to write: run at least one episode step")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise ReachError(f"OpenCV cannot write MP4 to {path}: check the folder is writable")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    os.replace(tmp, path)
    return path


def write_filmstrip(frames: Sequence[np.ndarray], path: str | Path, columns: int = 8) -> Path:
    """Tile up to `columns` evenly spaced RGB frames of an episode into one PNG."""
    if not frames:
        raise ReachError("no frames for a filmstrip")
    picks = np.linspace(0, len(frames) - 1, min(columns, len(frames))).round().astype(int)
    strip = np.concatenate([frames[i] for i in picks], axis=1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)):
        raise ReachError(f"could not write {path}")
    return path


def annotate(frame: np.ndarray, text: str) -> np.ndarray:
    """A copy of an RGB frame with a line of text in its top-left corner."""
    out = np.ascontiguousarray(frame).copy()
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out
