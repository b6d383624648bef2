"""Camera frame -> 84x84 grayscale, and the 4-frame stack."""

import numpy as np
import pytest

from policies.errors import ObservationError
from policies.observation import OBSERVATION_SPEC, FrameStack, check_observation_batch, preprocess_frame


def test_uniform_rgb_frame_becomes_its_luma_at_84x84() -> None:
    rgb = np.empty((480, 640, 3), np.uint8)
    rgb[...] = (200, 100, 50)
    gray = preprocess_frame(rgb)
    assert gray.shape == (84, 84) and gray.dtype == np.uint8
    luma = 0.299 * 200 + 0.587 * 100 + 0.114 * 50
    assert np.all(np.abs(gray.astype(float) - luma) <= 1)


def test_geometry_is_kept_when_resizing() -> None:
    frame = np.zeros((168, 252), np.uint8)
    frame[:, :126] = 255  # left half white
    gray = preprocess_frame(frame)
    assert (gray[:, :41] == 255).all() and (gray[:, 43:] == 0).all()


@pytest.mark.parametrize("shape", [(84, 84), (84, 84, 1), (84, 84, 3), (84, 84, 4), (60, 90, 3)])
def test_accepted_layouts(shape: tuple[int, ...]) -> None:
    frame = np.random.default_rng(0).integers(0, 256, size=shape, dtype=np.uint8)
    out = preprocess_frame(frame)
    assert out.shape == OBSERVATION_SPEC.frame_shape and out.dtype == np.uint8


def test_84x84_gray_passes_through_unchanged() -> None:
    frame = np.random.default_rng(1).integers(0, 256, size=(84, 84), dtype=np.uint8)
    np.testing.assert_array_equal(preprocess_frame(frame), frame)


@pytest.mark.parametrize(("frame", "match"), [
    (np.zeros((84, 84, 3), np.float32), "dtype is float32; expected uint8"),
    (np.zeros((0, 0, 3), np.uint8), "empty"),
    (np.zeros((0, 84), np.uint8), "empty"),
    (np.zeros(84, np.uint8), "shape"),
    (np.zeros((84, 84, 2), np.uint8), "shape"),
    (np.zeros((2, 84, 84, 3), np.uint8), "shape"),
    ([[0, 1]], "numpy array"),
])
def test_bad_frames_are_refused_with_a_clear_message(frame: object, match: str) -> None:
    with pytest.raises(ObservationError, match=match):
        preprocess_frame(frame)  # type: ignore[arg-type]


def _frame(value: int) -> np.ndarray:
    return np.full((120, 160, 3), value, np.uint8)


def test_reset_fills_the_stack_with_the_first_frame() -> None:
    obs = FrameStack().reset(_frame(10))
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert (obs == 10).all()


def test_push_keeps_the_newest_four_oldest_first() -> None:
    stack = FrameStack()
    stack.reset(_frame(1))
    for v in (2, 3, 4, 5, 6):
        obs = stack.push(_frame(v))
    assert [int(f[0, 0]) for f in obs] == [3, 4, 5, 6]
    first = stack.push(_frame(7))
    second = stack.push(_frame(8))
    assert int(first[-1, 0, 0]) == 7, "returned observations must not alias the stack"
    assert [int(f[0, 0]) for f in second] == [5, 6, 7, 8]


def test_push_before_reset_is_refused() -> None:
    with pytest.raises(ObservationError, match="reset"):
        FrameStack().push(_frame(1))


def test_check_observation_batch_adds_batch_axis_and_refuses_wrong_shape() -> None:
    assert check_observation_batch(np.zeros((4, 84, 84), np.uint8)).shape == (1, 4, 84, 84)
    with pytest.raises(ObservationError, match="FrameStack"):
        check_observation_batch(np.zeros((3, 84, 84), np.uint8))
    with pytest.raises(ObservationError):
        check_observation_batch(np.zeros((4, 84, 84), np.float32))


def test_a_4_3_frame_is_cropped_to_its_centre_square_not_squashed() -> None:
    """A real camera's 640x480 frame: the policy gets the centre 480x480 (the square view it was trained on)."""
    rng = np.random.default_rng(0)
    square = rng.integers(0, 256, size=(480, 480, 3), dtype=np.uint8)
    wide = np.zeros((480, 640, 3), dtype=np.uint8)
    wide[:, 80:560] = square
    wide[:, :80] = 255  # the margins a squash would fold in
    wide[:, 560:] = 255
    np.testing.assert_array_equal(preprocess_frame(wide), preprocess_frame(square))
    tall = np.full((640, 480, 3), 255, dtype=np.uint8)
    tall[80:560] = square
    np.testing.assert_array_equal(preprocess_frame(tall), preprocess_frame(square))


def test_centre_crop_keeps_a_frame_of_the_right_ratio_and_centres_the_rest() -> None:
    from hal.camera import centre_crop

    frame = np.arange(6 * 8).reshape(6, 8)
    assert centre_crop(frame, 4, 3) is frame
    np.testing.assert_array_equal(centre_crop(frame, 1, 1), frame[:, 1:7])
    np.testing.assert_array_equal(centre_crop(frame, 2, 1), frame[1:5])
