"""Where a policy's zoomed view looks: the window of the camera's view around the target ball.

A policy with a zoomed view (`policies.observation.ObservationSpec.zoom`) sees, beside each camera frame, the
part of the view around the target magnified `zoom` times, so the last centimetres of a reach, which span a
pixel or two of the 84x84 frame, span several (`reach-stack bench views`: a CNN reading the tool-to-target
offset from one frame is off by a median 1.79 cm within 4 cm of the target from the 84x84 view, 0.83 cm from
a 4x window and 0.70 cm from both; puma560, stand-v1; docs/tuning.md). The window is found in the camera's own
frame, by the target ball's colour (`calibration.localisation.detect_blob`), so a real arm finds it the same
way the simulator does: nothing here reads where the target truly is.
"""

from __future__ import annotations

import numpy as np

from calibration.localisation import BlobDetectorConfig, detect_blob
from hal.camera import ImageWindow, centre_crop
from reach_stack.scene_objects import TargetLooks


def window_detector(looks: TargetLooks) -> BlobDetectorConfig:
    """The colour threshold of the target ball of `looks`. A ball less than half visible is not a fix (its
    centroid would be off by pixels); the fill bound is lower than the localiser's 0.8 because a ball 6-8 px
    across at 84x84 fills less of its enclosing circle: with 0.8, 44 of 60 puma560 episodes found the window at
    their first frame, with 0.5, 57 (stand-v1, seeds 5000-5059)."""
    return BlobDetectorConfig(rgb=looks.rgba[:3], min_area_px=4.0, min_fill_ratio=0.5)


def target_window(frame_rgb: np.ndarray, detector: BlobDetectorConfig, zoom: float) -> ImageWindow | None:
    """The window magnified `zoom` times around the target ball in `frame_rgb` (H x W x 3 uint8; its centre
    square is the view, `hal.camera.centre_crop`), or None when the ball is not found."""
    square = centre_crop(frame_rgb, 1, 1)
    blob = detect_blob(np.ascontiguousarray(square), detector)
    if blob is None:
        return None
    side = square.shape[0]
    x_px, y_px = blob.centre_px
    return ImageWindow(2.0 * (x_px + 0.5) / side - 1.0, 1.0 - 2.0 * (y_px + 0.5) / side, 1.0 / zoom).clamped()
